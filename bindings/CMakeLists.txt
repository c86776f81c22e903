find_package(Python 3.11 REQUIRED COMPONENTS Interpreter Development.Module)
find_package(pybind11 CONFIG REQUIRED)

pybind11_add_module(_core core.cpp shm.cpp isio.cpp)
target_link_libraries(_core PRIVATE aopredict_rt)
target_compile_options(_core PRIVATE -Wall -Wextra)
install(TARGETS _core DESTINATION aopredict)

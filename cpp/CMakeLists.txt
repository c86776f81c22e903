# aopredict_core: the real-time predictor and POL reconstructor (static, PIC).
add_library(aopredict_core STATIC
  src/filter_matrix.cpp
  src/predictor.cpp
  src/pol.cpp
  src/timing.cpp
  src/shm_stream.cpp
  src/filter_channel.cpp
)
target_include_directories(aopredict_core PUBLIC ${CMAKE_CURRENT_SOURCE_DIR}/include)
find_package(Threads REQUIRED)
target_link_libraries(aopredict_core PUBLIC Eigen3::Eigen Threads::Threads rt)
target_compile_options(aopredict_core PRIVATE -O3 -Wall -Wextra)

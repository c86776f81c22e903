# aopredict_core: the real-time predictor and POL reconstructor (static, PIC).
add_library(aopredict_core STATIC
  src/filter_matrix.cpp
  src/predictor.cpp
  src/pol.cpp
  src/timing.cpp
)
target_include_directories(aopredict_core PUBLIC ${CMAKE_CURRENT_SOURCE_DIR}/include)
target_link_libraries(aopredict_core PUBLIC Eigen3::Eigen)
target_compile_options(aopredict_core PRIVATE -O3 -Wall -Wextra)

# aopredict_core: the real-time predictor and POL reconstructor (static, PIC).
add_library(aopredict_core STATIC
  src/filter_matrix.cpp
  src/predictor.cpp
  src/pol.cpp
  src/timing.cpp
  src/shm_segment.cpp
  src/shm_stream.cpp
  src/filter_channel.cpp
  src/npy.cpp
  src/frame_stream.cpp
  src/isio.cpp
  src/command_history.cpp
  src/rtc.cpp
)
target_include_directories(aopredict_core PUBLIC ${CMAKE_CURRENT_SOURCE_DIR}/include)
find_package(Threads REQUIRED)
target_link_libraries(aopredict_core PUBLIC Eigen3::Eigen Threads::Threads rt)
target_compile_options(aopredict_core PRIVATE -O3 -Wall -Wextra)

# The daemon and the WFS emulator of the latency benchmark.
add_executable(aopredict-rtc rtc/main.cpp)
add_executable(aopredict-wfs-emulator rtc/wfs_emulator.cpp)
foreach(t aopredict-rtc aopredict-wfs-emulator)
  target_link_libraries(${t} PRIVATE aopredict_core)
  target_compile_options(${t} PRIVATE -O3 -Wall -Wextra)
endforeach()
if(SKBUILD)
  install(TARGETS aopredict-rtc aopredict-wfs-emulator DESTINATION ${SKBUILD_SCRIPTS_DIR})
endif()

# Two libraries (static, PIC):
#  aopredict_core  the portable compute library: FilterMatrix, Predictor, LocalFilterMatrix,
#                  LocalPredictor, LocalBatchProduct, PolReconstructor, the
#                  latency timer and the .npy reader; standard C++ and Eigen only. Installed and
#                  exported as aopredict::core, for other RTCs.
#  aopredict_rt    the real-time layer (Linux): shared-memory streams, the filter channel,
#                  ImageStreamIO streams, the daemon's engine. Links aopredict_core.
set(AOPREDICT_CORE_HEADERS
  include/aopredict/filter_matrix.hpp include/aopredict/finite.hpp include/aopredict/local_batch.hpp
  include/aopredict/local_filter.hpp
  include/aopredict/npy.hpp
  include/aopredict/pol.hpp include/aopredict/predictor.hpp include/aopredict/status.hpp
  include/aopredict/timing.hpp)
add_library(aopredict_core STATIC
  src/filter_matrix.cpp
  src/local_batch.cpp
  src/local_filter.cpp
  src/predictor.cpp
  src/pol.cpp
  src/timing.cpp
  src/npy.cpp
)
target_include_directories(aopredict_core PUBLIC
  $<BUILD_INTERFACE:${CMAKE_CURRENT_SOURCE_DIR}/include> $<INSTALL_INTERFACE:include>)
target_link_libraries(aopredict_core PUBLIC Eigen3::Eigen)
# The classes hold Eigen objects whose heap alignment Eigen derives from the target CPU: fixed
# here for the library and everything that includes its headers, so that a consumer built
# without -march=native frees what the library allocated (else: heap corruption).
target_compile_definitions(aopredict_core PUBLIC EIGEN_MAX_ALIGN_BYTES=64)
target_compile_options(aopredict_core PRIVATE -O3 -Wall -Wextra)
set_target_properties(aopredict_core PROPERTIES EXPORT_NAME core)
add_library(aopredict::core ALIAS aopredict_core)

add_library(aopredict_rt STATIC
  src/shm_segment.cpp
  src/shm_stream.cpp
  src/filter_channel.cpp
  src/frame_stream.cpp
  src/isio.cpp
  src/command_history.cpp
  src/rtc.cpp
)
target_include_directories(aopredict_rt PUBLIC ${CMAKE_CURRENT_SOURCE_DIR}/include)
find_package(Threads REQUIRED)
target_link_libraries(aopredict_rt PUBLIC aopredict_core Threads::Threads rt)
target_compile_options(aopredict_rt PRIVATE -O3 -Wall -Wextra)

# The daemon and the WFS emulator of the latency benchmark.
add_executable(aopredict-rtc rtc/main.cpp)
add_executable(aopredict-wfs-emulator rtc/wfs_emulator.cpp)
foreach(t aopredict-rtc aopredict-wfs-emulator)
  target_link_libraries(${t} PRIVATE aopredict_rt)
  target_compile_options(${t} PRIVATE -O3 -Wall -Wextra)
endforeach()
if(SKBUILD)
  install(TARGETS aopredict-rtc aopredict-wfs-emulator DESTINATION ${SKBUILD_SCRIPTS_DIR})
else()
  # cmake --install: the compute library, its headers and a CMake package
  # (find_package(aopredict) -> aopredict::core), and the daemon.
  include(GNUInstallDirs)
  include(CMakePackageConfigHelpers)
  install(TARGETS aopredict_core EXPORT aopredictTargets ARCHIVE DESTINATION ${CMAKE_INSTALL_LIBDIR})
  install(FILES ${AOPREDICT_CORE_HEADERS} DESTINATION ${CMAKE_INSTALL_INCLUDEDIR}/aopredict)
  install(TARGETS aopredict-rtc RUNTIME DESTINATION ${CMAKE_INSTALL_BINDIR})
  set(AOPREDICT_CMAKE_DIR ${CMAKE_INSTALL_LIBDIR}/cmake/aopredict)
  install(EXPORT aopredictTargets NAMESPACE aopredict:: DESTINATION ${AOPREDICT_CMAKE_DIR})
  configure_package_config_file(${CMAKE_CURRENT_SOURCE_DIR}/aopredictConfig.cmake.in
    ${CMAKE_CURRENT_BINARY_DIR}/aopredictConfig.cmake INSTALL_DESTINATION ${AOPREDICT_CMAKE_DIR})
  write_basic_package_version_file(${CMAKE_CURRENT_BINARY_DIR}/aopredictConfigVersion.cmake
    VERSION ${PROJECT_VERSION} COMPATIBILITY SameMinorVersion)
  install(FILES ${CMAKE_CURRENT_BINARY_DIR}/aopredictConfig.cmake
    ${CMAKE_CURRENT_BINARY_DIR}/aopredictConfigVersion.cmake DESTINATION ${AOPREDICT_CMAKE_DIR})
endif()

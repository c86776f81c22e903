find_package(GTest REQUIRED)
find_package(Threads REQUIRED)
include(GoogleTest)

set(AOPREDICT_TEST_FLAGS -Wall -Wextra)

add_executable(test_predictor test_predictor.cpp)
add_executable(test_pol test_pol.cpp)
add_executable(test_local_filter test_local_filter.cpp)
add_executable(test_shm_stream test_shm_stream.cpp)
add_executable(test_filter_channel test_filter_channel.cpp)
add_executable(test_rtc test_rtc.cpp)
add_executable(test_rtc_faults test_rtc_faults.cpp)
add_executable(test_rtc_late test_rtc_late.cpp)
# Hostile other processes: headers rewritten, segments truncated, foreign owners.
add_executable(test_shm_hostile test_shm_hostile.cpp)
# The shared-memory suites carry the ctest label "shm": make ctest-tsan builds
# only these and runs them under ThreadSanitizer (ctest -L shm).
set(AOPREDICT_SHM_TESTS test_shm_stream test_filter_channel test_shm_hostile)
foreach(t test_predictor test_local_filter test_pol test_shm_stream test_filter_channel test_rtc test_rtc_faults test_rtc_late test_shm_hostile)
  target_link_libraries(${t} PRIVATE aopredict_rt GTest::gtest_main)
  target_compile_options(${t} PRIVATE ${AOPREDICT_TEST_FLAGS})
  if(t IN_LIST AOPREDICT_SHM_TESTS)
    gtest_discover_tests(${t} PROPERTIES LABELS shm)
  else()
    gtest_discover_tests(${t})
  endif()
endforeach()

# No heap allocation per frame: counting operator new/delete, malloc wrapped
# by the linker, and Eigen's own check. The library is rebuilt with
# EIGEN_RUNTIME_NO_MALLOC so that every Eigen instantiation carries the check.
get_target_property(AOPREDICT_CORE_SOURCES aopredict_core SOURCES)
get_target_property(AOPREDICT_RT_SOURCES aopredict_rt SOURCES)
list(APPEND AOPREDICT_CORE_SOURCES ${AOPREDICT_RT_SOURCES})
list(TRANSFORM AOPREDICT_CORE_SOURCES PREPEND ${PROJECT_SOURCE_DIR}/cpp/)
add_executable(test_no_alloc test_no_alloc.cpp ${AOPREDICT_CORE_SOURCES})
target_include_directories(test_no_alloc PRIVATE ${PROJECT_SOURCE_DIR}/cpp/include)
target_compile_definitions(test_no_alloc PRIVATE EIGEN_RUNTIME_NO_MALLOC)
# -UNDEBUG: Eigen's malloc check is an eigen_assert.
target_compile_options(test_no_alloc PRIVATE -O3 -UNDEBUG ${AOPREDICT_TEST_FLAGS})
target_link_libraries(test_no_alloc PRIVATE Eigen3::Eigen Threads::Threads rt GTest::gtest_main)
target_link_options(test_no_alloc PRIVATE
  -Wl,--wrap=malloc -Wl,--wrap=calloc -Wl,--wrap=realloc -Wl,--wrap=aligned_alloc
  -Wl,--wrap=posix_memalign)
gtest_discover_tests(test_no_alloc)

# Micro-benchmark, built but not a test.
add_executable(bench_predictor bench_predictor.cpp)
target_link_libraries(bench_predictor PRIVATE aopredict_core)

# An outside project links the installed aopredict::core (find_package), as another RTC would:
# install this build into a scratch prefix, configure and build tests/consumer against it, run
# it. Not under sanitizers: the consumer is built without them.
if(NOT AOPREDICT_SANITIZE)
  add_test(NAME installed_consumer
    COMMAND ${CMAKE_COMMAND} -DBUILD_DIR=${PROJECT_BINARY_DIR} -DSOURCE_DIR=${PROJECT_SOURCE_DIR}
            -DWORK_DIR=${CMAKE_CURRENT_BINARY_DIR}/consumer -DGENERATOR=${CMAKE_GENERATOR}
            -P ${CMAKE_CURRENT_SOURCE_DIR}/consumer/run.cmake)
endif()
target_compile_options(bench_predictor PRIVATE -O3 ${AOPREDICT_TEST_FLAGS})

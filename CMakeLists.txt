cmake_minimum_required(VERSION 3.18)
project(aopredict VERSION 0.1.0 LANGUAGES CXX)

set(CMAKE_CXX_STANDARD 17)
set(CMAKE_CXX_STANDARD_REQUIRED ON)
set(CMAKE_POSITION_INDEPENDENT_CODE ON)
if(NOT CMAKE_BUILD_TYPE)
  set(CMAKE_BUILD_TYPE Release)
endif()

option(AOPREDICT_NATIVE "Tune for this CPU (-march=native): the RTC is built where it runs" ON)
option(AOPREDICT_BUILD_TESTS "Build the GoogleTest suite (ctest)" OFF)
set(AOPREDICT_SANITIZE "" CACHE STRING "Sanitizers for every target, e.g. address,undefined")

find_package(Eigen3 3.4 CONFIG REQUIRED)

if(AOPREDICT_NATIVE)
  add_compile_options(-march=native)
endif()
if(AOPREDICT_SANITIZE)
  add_compile_options(-fsanitize=${AOPREDICT_SANITIZE} -fno-omit-frame-pointer -fno-sanitize-recover=all)
  add_link_options(-fsanitize=${AOPREDICT_SANITIZE})
endif()

add_subdirectory(cpp)

if(SKBUILD)
  add_subdirectory(bindings)
endif()

if(AOPREDICT_BUILD_TESTS)
  enable_testing()
  add_subdirectory(cpp/tests)
endif()

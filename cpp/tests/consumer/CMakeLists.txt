# An outside project that links the installed aopredict (ctest: installed_consumer).
cmake_minimum_required(VERSION 3.18)
project(aopredict_consumer LANGUAGES CXX)
set(CMAKE_CXX_STANDARD 17)
find_package(aopredict 0.1 CONFIG REQUIRED)
add_executable(consumer main.cpp)
target_link_libraries(consumer PRIVATE aopredict::core)

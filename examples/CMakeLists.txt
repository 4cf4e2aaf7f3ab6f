# The C and C++ examples built against an installed powerbev (scripts/install-capi.sh PREFIX):
#   cmake -S examples -B build -DCMAKE_PREFIX_PATH=PREFIX && cmake --build build
cmake_minimum_required(VERSION 3.16)
project(powerbev_examples C CXX)
find_package(powerbev 0.1 REQUIRED)

add_executable(stream_c c/stream.c)
target_link_libraries(stream_c PRIVATE powerbev::powerbev m)

add_executable(stream_c_static c/stream.c)
target_link_libraries(stream_c_static PRIVATE powerbev::static m)

add_executable(stream_cpp cpp/stream.cpp)
target_include_directories(stream_cpp PRIVATE c)
target_compile_features(stream_cpp PRIVATE cxx_std_17)
target_link_libraries(stream_cpp PRIVATE powerbev::powerbev)

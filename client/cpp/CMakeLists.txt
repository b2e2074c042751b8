# A small C++ client of matmap built only from protos/matmap/v1 (gRPC C++ from Debian:
# libgrpc++-dev protobuf-compiler-grpc). Build:
#   cmake -S client/cpp -B build/cpp && cmake --build build/cpp -j2
#   build/cpp/matmap_example 127.0.0.1:50051
cmake_minimum_required(VERSION 3.16)
project(matmap_cpp_example CXX)
set(CMAKE_CXX_STANDARD 17)
set(CMAKE_CXX_STANDARD_REQUIRED ON)

find_package(PkgConfig REQUIRED)
pkg_check_modules(GRPCPP REQUIRED IMPORTED_TARGET grpc++)
pkg_check_modules(PROTOBUF REQUIRED IMPORTED_TARGET protobuf)
find_program(PROTOC protoc REQUIRED)
find_program(GRPC_CPP_PLUGIN grpc_cpp_plugin REQUIRED)

get_filename_component(PROTO_ROOT "${CMAKE_CURRENT_SOURCE_DIR}/../../protos" ABSOLUTE)
set(PROTOS types segmentation mapping)
set(GENERATED "")
foreach(name ${PROTOS})
  set(src "${PROTO_ROOT}/matmap/v1/${name}.proto")
  set(out "${CMAKE_CURRENT_BINARY_DIR}/matmap/v1/${name}")
  list(APPEND GENERATED "${out}.pb.cc" "${out}.grpc.pb.cc")
  add_custom_command(
    OUTPUT "${out}.pb.cc" "${out}.pb.h" "${out}.grpc.pb.cc" "${out}.grpc.pb.h"
    COMMAND ${PROTOC} -I "${PROTO_ROOT}" --cpp_out "${CMAKE_CURRENT_BINARY_DIR}"
            --grpc_out "${CMAKE_CURRENT_BINARY_DIR}" --plugin=protoc-gen-grpc=${GRPC_CPP_PLUGIN} "${src}"
    DEPENDS "${src}")
endforeach()

add_executable(matmap_example matmap_example.cc ${GENERATED})
target_include_directories(matmap_example PRIVATE "${CMAKE_CURRENT_BINARY_DIR}")
target_link_libraries(matmap_example PRIVATE PkgConfig::GRPCPP PkgConfig::PROTOBUF)

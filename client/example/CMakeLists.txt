# A program outside the Revisit tree that uses the installed client library:
#   cmake --install build --prefix /opt/revisit
#   cmake -S client/example -B example-build -DCMAKE_PREFIX_PATH=/opt/revisit && cmake --build example-build
cmake_minimum_required(VERSION 3.18)
project(revisit_client_example LANGUAGES CXX)
set(CMAKE_CXX_STANDARD 17)
find_package(Revisit 0.1 REQUIRED)
add_executable(revisit-hello main.cc)
target_link_libraries(revisit-hello PRIVATE revisit::client)

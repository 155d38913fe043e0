cmake_minimum_required(VERSION 3.25)
project(qualm VERSION 0.1.0 LANGUAGES CXX)

# C++20 everywhere; fastddsgen 2.3's generated code compiles as C++20 too.
set(CMAKE_CXX_STANDARD 20)
set(CMAKE_CXX_STANDARD_REQUIRED ON)
set(CMAKE_CXX_EXTENSIONS OFF)
set(CMAKE_EXPORT_COMPILE_COMMANDS ON)
if(NOT CMAKE_BUILD_TYPE AND NOT CMAKE_CONFIGURATION_TYPES)
  set(CMAKE_BUILD_TYPE Release CACHE STRING "Build type" FORCE)
endif()

option(QUALM_BUILD_TESTS "Build the GoogleTest suites" ON)
option(QUALM_BUILD_BENCH "Build the benchmarks in bench/" ON)

list(APPEND CMAKE_MODULE_PATH ${CMAKE_CURRENT_SOURCE_DIR}/cmake)
include(QualmHelpers)

find_package(Eigen3 3.4 REQUIRED NO_MODULE)
find_package(fastcdr REQUIRED)
find_package(fastrtps REQUIRED)
find_package(nlohmann_json REQUIRED)
find_package(CLI11 REQUIRED)
find_package(spdlog REQUIRED)
find_package(Threads REQUIRED)

# Warnings apply to Qualm's own targets only (generated DDS code is compiled quietly).
set(QUALM_WARNINGS -Wall -Wextra)

# First: every library and executable may ask where the shipped files are (qualm::install).
add_subdirectory(install)
# Then the conventions and small utilities every layer shares (qualm::base).
add_subdirectory(base)
add_subdirectory(idl)
add_subdirectory(uq)
# The demonstration types and dataset format (qualm::demos): `qualm dataset` writes them from
# the simulator, the model trainer reads them; before both, as it depends on neither.
add_subdirectory(demos)
add_subdirectory(services/common)
foreach(dir model sim storage eval)
  if(EXISTS ${CMAKE_CURRENT_SOURCE_DIR}/${dir}/CMakeLists.txt)
    add_subdirectory(${dir})
  endif()
endforeach()
add_subdirectory(services)
# Replay testing uses the services' libraries (policy query, uncertainty tracker).
if(EXISTS ${CMAKE_CURRENT_SOURCE_DIR}/replay/CMakeLists.txt AND TARGET qualm::eval)
  add_subdirectory(replay)
endif()
add_subdirectory(tools)

if(QUALM_BUILD_TESTS)
  enable_testing()
  find_package(GTest REQUIRED)
  include(GoogleTest)
  add_subdirectory(tests)
endif()
if(QUALM_BUILD_BENCH)
  find_package(benchmark REQUIRED)
  add_subdirectory(bench)
endif()

# libFuzzer targets (fuzz/, docs/fuzzing.md): clang only, in a build of their own (scripts/fuzz).
option(QUALM_FUZZ "Build the libFuzzer targets in fuzz/ (needs clang)" OFF)
if(QUALM_FUZZ)
  add_subdirectory(fuzz)
endif()

# Last: install() rules for the targets above, and the Debian package (cpack).
include(QualmPackage)

# Benchmarks: not tests. Each prints its figures next to a peer measured in the same run.
function(qualm_bench name)
  cmake_parse_arguments(ARG "" "" "SOURCES;DEPS" ${ARGN})
  add_executable(${name} ${ARG_SOURCES})
  target_compile_options(${name} PRIVATE ${QUALM_WARNINGS})
  target_include_directories(${name} PRIVATE ${PROJECT_SOURCE_DIR})
  target_link_libraries(${name} PRIVATE ${ARG_DEPS})
endfunction()

qualm_bench(bench_uncertainty_latency SOURCES uncertainty_latency.cpp
            DEPS qualm::dds qualm::uq spdlog::spdlog CLI11::CLI11 nlohmann_json::nlohmann_json)
if(TARGET qualm::sim AND EXISTS ${CMAKE_CURRENT_SOURCE_DIR}/sim.cpp)
  qualm_bench(bench_sim SOURCES sim.cpp DEPS qualm::sim benchmark::benchmark)
endif()
if(TARGET qualm::model AND EXISTS ${CMAKE_CURRENT_SOURCE_DIR}/model.cpp)
  qualm_bench(bench_model SOURCES model.cpp DEPS qualm::model benchmark::benchmark
              nlohmann_json::nlohmann_json)
endif()
if(TARGET qualm::model)
  qualm_bench(bench_detector_cost SOURCES detector_cost.cpp
              DEPS qualm::model qualm::uq qualm::base CLI11::CLI11 nlohmann_json::nlohmann_json)
endif()
# The LibTorch peer of the model: built only when LibTorch is found (Debian:
# apt-get install libtorch-dev); CI without it just skips the target.
if(TARGET qualm::model AND EXISTS ${CMAKE_CURRENT_SOURCE_DIR}/torch_peer.cpp)
  find_package(LibTorch QUIET)
  if(LibTorch_FOUND)
    qualm_bench(bench_torch_peer SOURCES torch_peer.cpp
                DEPS qualm::model LibTorch::LibTorch CLI11::CLI11 nlohmann_json::nlohmann_json)
  else()
    message(STATUS "LibTorch not found: bench_torch_peer skipped (apt-get install libtorch-dev)")
  endif()
endif()
if(TARGET qualm::sim AND EXISTS ${CMAKE_CURRENT_SOURCE_DIR}/render.cpp)
  qualm_bench(bench_render SOURCES render.cpp DEPS qualm::sim benchmark::benchmark)
endif()
if(TARGET qualm::dashboard AND EXISTS ${CMAKE_CURRENT_SOURCE_DIR}/dashboard.cpp)
  qualm_bench(bench_dashboard SOURCES dashboard.cpp DEPS qualm::dashboard CLI11::CLI11
              nlohmann_json::nlohmann_json)
endif()
if(TARGET qualm-dashboard AND EXISTS ${CMAKE_CURRENT_SOURCE_DIR}/dashboard_attack.cpp)
  qualm_bench(bench_dashboard_attack SOURCES dashboard_attack.cpp
              DEPS qualm::dashboard CLI11::CLI11)
  target_compile_definitions(bench_dashboard_attack
                             PRIVATE QUALM_DASHBOARD_BINARY="$<TARGET_FILE:qualm-dashboard>")
  add_dependencies(bench_dashboard_attack qualm-dashboard)
endif()
if(TARGET qualm::storage)
  qualm_bench(bench_storage SOURCES storage.cpp DEPS qualm::storage CLI11::CLI11)
endif()
if(TARGET qualm::eval AND TARGET qualm-robot AND TARGET qualm-policy)
  qualm_bench(bench_fleet SOURCES fleet.cpp DEPS qualm::eval qualm::dds spdlog::spdlog CLI11::CLI11)
  target_compile_definitions(bench_fleet PRIVATE QUALM_SOURCE_DIR="${PROJECT_SOURCE_DIR}")
  add_dependencies(bench_fleet qualm-robot qualm-policy qualm-uncertainty qualm-storage)
endif()
if(TARGET qualm::sim AND TARGET qualm::storage AND TARGET qualm-robot AND TARGET qualm-storage)
  find_package(OpenCV REQUIRED COMPONENTS core imgproc imgcodecs)
  qualm_bench(bench_capacity SOURCES capacity.cpp
              DEPS qualm::sim qualm::storage qualm::dds ${OpenCV_LIBS} spdlog::spdlog CLI11::CLI11
                   nlohmann_json::nlohmann_json)
  target_include_directories(bench_capacity PRIVATE ${OpenCV_INCLUDE_DIRS})
  add_dependencies(bench_capacity qualm-robot qualm-policy qualm-uncertainty qualm-storage)
endif()

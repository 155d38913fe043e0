# Benchmarks: not tests. Each prints its figures next to a peer measured in the same run.
function(qualm_bench name)
  cmake_parse_arguments(ARG "" "" "SOURCES;DEPS" ${ARGN})
  add_executable(${name} ${ARG_SOURCES})
  target_compile_options(${name} PRIVATE ${QUALM_WARNINGS})
  target_include_directories(${name} PRIVATE ${PROJECT_SOURCE_DIR})
  target_link_libraries(${name} PRIVATE ${ARG_DEPS})
endfunction()

qualm_bench(bench_uncertainty_latency SOURCES uncertainty_latency.cpp
            DEPS qualm::dds qualm::uq spdlog::spdlog CLI11::CLI11)
if(TARGET qualm::sim AND EXISTS ${CMAKE_CURRENT_SOURCE_DIR}/sim.cpp)
  qualm_bench(bench_sim SOURCES sim.cpp DEPS qualm::sim benchmark::benchmark)
endif()
if(TARGET qualm::model AND EXISTS ${CMAKE_CURRENT_SOURCE_DIR}/model.cpp)
  qualm_bench(bench_model SOURCES model.cpp DEPS qualm::model benchmark::benchmark)
endif()

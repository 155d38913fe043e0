# qualm::eval: closed-loop rollouts of a model with both detectors on the same rollout,
# per-episode scores, the paper's tables and conformal alert metrics. No DDS.
find_package(OpenMP)
qualm_library(eval SOURCES rollout.cpp report.cpp runner.cpp shard.cpp
              DEPS qualm::base qualm::model qualm::sim qualm::uq qualm::storage nlohmann_json::nlohmann_json
                   Threads::Threads)
if(OpenMP_CXX_FOUND)
  target_link_libraries(qualm_eval PRIVATE OpenMP::OpenMP_CXX)
endif()

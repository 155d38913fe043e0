# qualm::base — the small pieces every layer and every binary uses alike: the command-line
# conventions (exit codes, messages, parsing), times for humans, one table / CSV / JSON
# writer, one progress reporter and one parallel-for. No DDS, no model.
find_package(OpenMP)
qualm_library(base SOURCES cli.cpp progress.cpp table.cpp time.cpp
              DEPS CLI11::CLI11 spdlog::spdlog nlohmann_json::nlohmann_json)
if(OpenMP_CXX_FOUND)
  target_link_libraries(qualm_base PUBLIC OpenMP::OpenMP_CXX)
endif()

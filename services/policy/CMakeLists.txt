# The policy service: a loaded model answering Observations with PolicyOutputs.
qualm_library(policy_service SOURCES policy_service.cpp
              DEPS qualm::dds qualm::model nlohmann_json::nlohmann_json spdlog::spdlog)
add_executable(qualm-policy main.cpp)
target_compile_options(qualm-policy PRIVATE ${QUALM_WARNINGS})
target_link_libraries(qualm-policy PRIVATE qualm::policy_service qualm::install CLI11::CLI11)

# The robot service: a simulated robot driven by PolicyOutputs over DDS.
qualm_library(robot_service SOURCES robot_service.cpp
              DEPS qualm::dds qualm::sim nlohmann_json::nlohmann_json spdlog::spdlog)
add_executable(qualm-robot main.cpp)
target_compile_options(qualm-robot PRIVATE ${QUALM_WARNINGS})
target_link_libraries(qualm-robot PRIVATE qualm::robot_service qualm::install CLI11::CLI11)

# The uncertainty service: library (tracker, calibration, DDS service) + executable.
qualm_library(uncertainty_service SOURCES calibration.cpp tracker.cpp service.cpp
              DEPS qualm::dds qualm::uq nlohmann_json::nlohmann_json spdlog::spdlog)
add_executable(qualm-uncertainty main.cpp)
target_compile_options(qualm-uncertainty PRIVATE ${QUALM_WARNINGS})
target_link_libraries(qualm-uncertainty PRIVATE qualm::uncertainty_service CLI11::CLI11)

# The uncertainty service: the calibration file (no DDS, also used by `qualm eval`),
# the service library (tracker + DDS service) and the executable.
qualm_library(calibration SOURCES calibration.cpp DEPS nlohmann_json::nlohmann_json)
qualm_library(uncertainty_service SOURCES tracker.cpp service.cpp
              DEPS qualm::calibration qualm::dds qualm::uq spdlog::spdlog)
add_executable(qualm-uncertainty main.cpp)
target_compile_options(qualm-uncertainty PRIVATE ${QUALM_WARNINGS})
target_link_libraries(qualm-uncertainty PRIVATE qualm::uncertainty_service qualm::install CLI11::CLI11)

# The uncertainty service: the service library (tracker + DDS service) and the
# executable. The calibration file it reads is qualm::uq's (uq/calibration.hpp).
qualm_library(uncertainty_service SOURCES tracker.cpp service.cpp
              DEPS qualm::dds qualm::uq spdlog::spdlog)
add_executable(qualm-uncertainty main.cpp)
target_compile_options(qualm-uncertainty PRIVATE ${QUALM_WARNINGS})
target_link_libraries(qualm-uncertainty PRIVATE qualm::uncertainty_service qualm::install CLI11::CLI11)

# The fleet dashboard: library (server, API, live hub, DDS bridge, fixture generator) so
# tests and the benchmark start it in-process; executables qualm-dashboard and
# qualm-dashboard-fixture.
find_package(PkgConfig REQUIRED)
pkg_check_modules(HTTPLIB REQUIRED IMPORTED_TARGET cpp-httplib)
find_package(OpenCV REQUIRED COMPONENTS core imgproc imgcodecs)
qualm_library(dashboard SOURCES server.cpp front.cpp api.cpp live.cpp dds_bridge.cpp fixture.cpp
              DEPS qualm::storage qualm::dds PkgConfig::HTTPLIB nlohmann_json::nlohmann_json
                   spdlog::spdlog Threads::Threads
              PRIVATE_DEPS qualm::sim ${OpenCV_LIBS} qualm::install)
target_include_directories(qualm_dashboard PRIVATE ${OpenCV_INCLUDE_DIRS})

add_executable(qualm-dashboard main.cpp)
target_compile_options(qualm-dashboard PRIVATE ${QUALM_WARNINGS})
target_link_libraries(qualm-dashboard PRIVATE qualm::dashboard qualm::install qualm::base CLI11::CLI11)

add_executable(qualm-dashboard-fixture fixture_main.cpp)
target_compile_options(qualm-dashboard-fixture PRIVATE ${QUALM_WARNINGS})
target_link_libraries(qualm-dashboard-fixture PRIVATE qualm::dashboard qualm::install qualm::base CLI11::CLI11)

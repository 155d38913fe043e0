# The storage service: every topic into the SQLite episode database (qualm::storage).
find_package(OpenCV REQUIRED COMPONENTS core imgproc imgcodecs)
qualm_library(storage_service SOURCES storage_service.cpp
              DEPS qualm::dds qualm::storage spdlog::spdlog PRIVATE_DEPS ${OpenCV_LIBS})
target_include_directories(qualm_storage_service PRIVATE ${OpenCV_INCLUDE_DIRS})
add_executable(qualm-storage main.cpp)
target_compile_options(qualm-storage PRIVATE ${QUALM_WARNINGS})
target_link_libraries(qualm-storage PRIVATE qualm::storage_service qualm::install CLI11::CLI11)

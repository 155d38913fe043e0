# The `qualm` command: one binary, one source file per verb (tools/qualm/<verb>.cpp),
# each verb registering itself with the CLI (see tools/qualm/verbs.hpp).
file(GLOB QUALM_VERB_SOURCES CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/qualm/*.cpp)
add_executable(qualm ${QUALM_VERB_SOURCES})
target_compile_options(qualm PRIVATE ${QUALM_WARNINGS})
target_include_directories(qualm PRIVATE ${PROJECT_SOURCE_DIR})
target_link_libraries(qualm PRIVATE CLI11::CLI11 spdlog::spdlog nlohmann_json::nlohmann_json
                                    qualm::install qualm::base qualm::uq qualm::demos qualm::dds qualm::uncertainty_service qualm::storage)
foreach(lib model sim storage eval replay)
  if(TARGET qualm::${lib})
    target_link_libraries(qualm PRIVATE qualm::${lib})
    string(TOUPPER ${lib} LIB_UPPER)
    target_compile_definitions(qualm PRIVATE QUALM_HAVE_${LIB_UPPER}=1)
  endif()
endforeach()

# qualm-camera-bridge: the example robot bridge (a camera or video file as the robot).
find_package(OpenCV REQUIRED COMPONENTS core imgproc videoio)
add_executable(qualm-camera-bridge camera_bridge/camera_bridge.cpp)
target_compile_options(qualm-camera-bridge PRIVATE ${QUALM_WARNINGS})
target_include_directories(qualm-camera-bridge PRIVATE ${PROJECT_SOURCE_DIR} ${OpenCV_INCLUDE_DIRS})
target_link_libraries(qualm-camera-bridge PRIVATE qualm::dds qualm::install qualm::base CLI11::CLI11 spdlog::spdlog
                                                  ${OpenCV_LIBS})

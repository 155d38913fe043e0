# qualm::replay: replay testing of recorded episodes (`qualm replay`): selection and
# loading from the episode database, open-loop replay over DDS, offline re-scoring and
# closed-loop re-simulation through the services' own code, the compare report and its
# release gates.
find_package(OpenCV REQUIRED COMPONENTS core imgproc imgcodecs)
qualm_library(replay SOURCES recording.cpp compare.cpp rescore.cpp dds_replay.cpp gate.cpp
              DEPS qualm::storage qualm::model qualm::eval qualm::sim qualm::uq qualm::dds
                   qualm::uncertainty_service nlohmann_json::nlohmann_json spdlog::spdlog
              PRIVATE_DEPS ${OpenCV_LIBS})
target_include_directories(qualm_replay PRIVATE ${OpenCV_INCLUDE_DIRS})

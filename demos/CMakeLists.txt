# qualm::demos — the expert demonstration types and the dataset file format
# (docs/dataset.md): written by `qualm dataset` from the simulator's expert, read by the
# model trainer. Its own library so that neither side depends on the other: it uses only
# qualm::base (parallel decoding) and OpenCV (PNG), never qualm::sim or qualm::model.
find_package(OpenCV REQUIRED COMPONENTS core imgproc imgcodecs)
qualm_library(demos SOURCES dataset.cpp
              PRIVATE_DEPS qualm::base nlohmann_json::nlohmann_json ${OpenCV_LIBS})
target_include_directories(qualm_demos PRIVATE ${OpenCV_INCLUDE_DIRS})

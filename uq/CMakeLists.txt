# qualm::uq — the detectors (Eq. 5-7, consistency, fusion), failure-detection metrics and
# the calibration file: pure computation shared by the services and the offline tools.
qualm_library(uq SOURCES uncertainty.cpp metrics.cpp fusion.cpp calibration.cpp
              DEPS Eigen3::Eigen nlohmann_json::nlohmann_json)

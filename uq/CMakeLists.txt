qualm_library(uq SOURCES uncertainty.cpp metrics.cpp DEPS Eigen3::Eigen)

# qualm::dds: the DDS layer every service and tool uses (participant from a domain id,
# QoS from services/qos/qualm.xml by profile name, typed readers and writers, a
# WaitSet-driven dispatcher with clean SIGINT/SIGTERM shutdown, one validator per topic).
qualm_library(dds SOURCES dds.cpp dispatcher.cpp robot_filter.cpp topics.cpp validate.cpp json_file.cpp
                         robot_config.cpp
              DEPS qualm::topics qualm::install qualm::base spdlog::spdlog nlohmann_json::nlohmann_json
                   Threads::Threads)

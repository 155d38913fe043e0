find_package(SQLite3 REQUIRED)
qualm_library(storage SOURCES status.cpp database.cpp writer.cpp query.cpp
              DEPS SQLite::SQLite3 qualm::uq nlohmann_json::nlohmann_json Threads::Threads)

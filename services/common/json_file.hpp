// Reading a service's JSON configuration file with errors that name the file.
#pragma once

#include <nlohmann/json.hpp>

#include <string>

namespace qualm::dds {

/// Parses `path`; throws std::runtime_error "<path>: cannot be opened" or
/// "<path>: not valid JSON (<parser's message>)".
nlohmann::json read_json_file(const std::string& path);

}  // namespace qualm::dds

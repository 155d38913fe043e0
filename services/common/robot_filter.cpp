#include "services/common/robot_filter.hpp"

#include <cstdint>
#include <cstring>

namespace qualm::dds {

using ReturnCode = eprosima::fastrtps::types::ReturnCode_t;

std::optional<std::string> serialized_robot_id(const unsigned char* data, std::size_t length) {
  // 4 bytes of encapsulation (representation id, options), then the string: a 4-byte
  // length counting the terminating NUL, then the characters.
  constexpr std::size_t kHeader = 4, kLength = 4;
  if (!data || length < kHeader + kLength) return std::nullopt;
  const bool little_endian = data[1] & 0x01;  // CDR_LE = 0x0001, CDR_BE = 0x0000
  const unsigned char* p = data + kHeader;
  const std::uint32_t size = little_endian
                                 ? std::uint32_t(p[0]) | std::uint32_t(p[1]) << 8 |
                                       std::uint32_t(p[2]) << 16 | std::uint32_t(p[3]) << 24
                                 : std::uint32_t(p[3]) | std::uint32_t(p[2]) << 8 |
                                       std::uint32_t(p[1]) << 16 | std::uint32_t(p[0]) << 24;
  if (size == 0 || size > length - kHeader - kLength) return std::nullopt;
  const char* chars = reinterpret_cast<const char*>(p + kLength);
  if (chars[size - 1] != '\0') return std::nullopt;
  return std::string(chars);  // NUL-terminated within bounds (checked)
}

bool RobotFilter::evaluate(const SerializedPayload& payload, const FilterSampleInfo&,
                           const GUID_t&) const {
  const auto robot = serialized_robot_id(payload.data, payload.length);
  return robot && robots_.count(*robot) > 0;
}

ReturnCode RobotFilterFactory::create_content_filter(
    const char* filter_class_name, const char*, const eprosima::fastdds::dds::TopicDataType*,
    const char* filter_expression, const ParameterSeq& filter_parameters,
    eprosima::fastdds::dds::IContentFilter*& filter_instance) {
  if (!filter_class_name || std::strcmp(filter_class_name, kRobotFilterClass) != 0) {
    return ReturnCode::RETCODE_BAD_PARAMETER;
  }
  // nullptr: only the parameters of an existing filter change.
  if (filter_expression && std::strcmp(filter_expression, kRobotFilterExpression) != 0) {
    return ReturnCode::RETCODE_BAD_PARAMETER;
  }
  std::set<std::string> robots;
  for (std::size_t i = 0; i < filter_parameters.length(); ++i) {
    if (filter_parameters[i]) robots.insert(filter_parameters[i]);
  }
  if (filter_instance) {
    static_cast<RobotFilter*>(filter_instance)->set_robots(std::move(robots));
  } else {
    filter_instance = new RobotFilter(std::move(robots));
  }
  return ReturnCode::RETCODE_OK;
}

ReturnCode RobotFilterFactory::delete_content_filter(
    const char* filter_class_name, eprosima::fastdds::dds::IContentFilter* filter_instance) {
  if (!filter_class_name || std::strcmp(filter_class_name, kRobotFilterClass) != 0) {
    return ReturnCode::RETCODE_BAD_PARAMETER;
  }
  delete static_cast<RobotFilter*>(filter_instance);
  return ReturnCode::RETCODE_OK;
}

RobotFilterFactory& RobotFilterFactory::instance() {
  static RobotFilterFactory* factory = new RobotFilterFactory();  // outlives every participant
  return *factory;
}

}  // namespace qualm::dds

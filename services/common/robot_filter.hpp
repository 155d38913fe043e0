// The robot filter: a Fast DDS content filter class that passes the samples of a set of
// robots, reading only the sample's first member, the `@key string robot_id` every robot
// topic of idl/qualm.idl starts with. Writers evaluate it before sending (Fast DDS's
// writer-side filtering), so a reader of one robot neither receives nor deserializes the
// rest of a fleet's images and chunks. Fast DDS's own DDS-SQL filter would do the same
// but deserializes the whole sample into DynamicData first: with two camera images that
// costs the robot more than its simulator.
//
// Used through dds::Participant::make_robot_reader; every Participant registers the class,
// so writers in Qualm's processes can evaluate it. A writer that cannot (another vendor,
// a plain Fast DDS participant) sends every sample and the reader filters on arrival.
#pragma once

#include <fastdds/dds/topic/IContentFilter.hpp>
#include <fastdds/dds/topic/IContentFilterFactory.hpp>

#include <optional>
#include <set>
#include <string>

namespace qualm::dds {

/// The filter class name, as given to create_contentfilteredtopic.
inline constexpr const char* kRobotFilterClass = "QUALM_ROBOT_ID";
/// Its only expression; the parameters are the robot ids (not quoted).
inline constexpr const char* kRobotFilterExpression = "robot_id";

/// The robot_id of a serialized sample (CDR, either byte order): the leading string.
/// nullopt when the payload is too short or the string is not NUL-terminated in bounds.
std::optional<std::string> serialized_robot_id(const unsigned char* data, std::size_t length);

class RobotFilter final : public eprosima::fastdds::dds::IContentFilter {
 public:
  explicit RobotFilter(std::set<std::string> robots) : robots_(std::move(robots)) {}
  bool evaluate(const SerializedPayload& payload, const FilterSampleInfo& sample_info,
                const GUID_t& reader_guid) const override;
  void set_robots(std::set<std::string> robots) { robots_ = std::move(robots); }

 private:
  std::set<std::string> robots_;
};

class RobotFilterFactory final : public eprosima::fastdds::dds::IContentFilterFactory {
 public:
  ReturnCode_t create_content_filter(
      const char* filter_class_name, const char* type_name,
      const eprosima::fastdds::dds::TopicDataType* data_type, const char* filter_expression,
      const ParameterSeq& filter_parameters,
      eprosima::fastdds::dds::IContentFilter*& filter_instance) override;
  ReturnCode_t delete_content_filter(
      const char* filter_class_name,
      eprosima::fastdds::dds::IContentFilter* filter_instance) override;

  /// The one factory of the process (registered with every participant, never deleted).
  static RobotFilterFactory& instance();
};

}  // namespace qualm::dds

#include "services/common/dds.hpp"

#include "install/paths.hpp"
#include "services/common/robot_filter.hpp"

#include <fastdds/rtps/attributes/ServerAttributes.h>
#include <spdlog/spdlog.h>
#include <fastdds/dds/domain/DomainParticipantFactory.hpp>
#include <fastdds/dds/domain/DomainParticipantListener.hpp>
#include <fastdds/dds/log/Log.hpp>
#include <fastdds/dds/publisher/qos/DataWriterQos.hpp>
#include <fastdds/dds/publisher/qos/PublisherQos.hpp>
#include <fastdds/dds/subscriber/qos/DataReaderQos.hpp>
#include <fastdds/dds/subscriber/qos/SubscriberQos.hpp>
#include <fastdds/dds/topic/ContentFilteredTopic.hpp>

#include <algorithm>
#include <chrono>
#include <cstdlib>
#include <filesystem>
#include <map>
#include <mutex>
#include <set>
#include <sstream>
#include <stdexcept>

namespace qualm::dds {
namespace fdds = eprosima::fastdds::dds;
using ReturnCode = eprosima::fastrtps::types::ReturnCode_t;

namespace {

// Fast DDS keeps loaded profiles process-wide; load each file once.
void load_profiles_once(const std::string& path) {
  static std::mutex mutex;
  static std::set<std::string> loaded;
  std::lock_guard lock(mutex);
  if (loaded.count(path)) return;
  if (!std::filesystem::exists(path)) {
    throw std::runtime_error("QoS profile file not found: " + path +
                             " (set --qos-file or QUALM_QOS_FILE)");
  }
  if (fdds::DomainParticipantFactory::get_instance()->load_XML_profiles_file(path) !=
      ReturnCode::RETCODE_OK) {
    throw std::runtime_error("cannot load QoS profiles from " + path +
                             " (Fast DDS rejected the XML; its log above says where)");
  }
  loaded.insert(path);
}

// Makes `qos` a discovery-server client of `servers` (see resolve_discovery_server).
void use_discovery_servers(const std::string& servers, fdds::DomainParticipantQos& qos) {
  namespace rtps = eprosima::fastdds::rtps;
  std::string list = servers;
  std::replace(list.begin(), list.end(), ',', ';');
  // Fast DDS's own parser (the one behind ROS_DISCOVERY_SERVER): each position gets the
  // GUID prefix `fastdds discovery -i <position>` gives its server.
  rtps::RemoteServerList_t parsed;
  if (!rtps::load_environment_server_info(list, parsed) || parsed.empty()) {
    throw std::runtime_error("discovery server list '" + servers +
                             "' does not parse: expected host:port[,host:port...] (from "
                             "--discovery-server or QUALM_DISCOVERY_SERVER)");
  }
  auto& discovery = qos.wire_protocol().builtin.discovery_config;
  discovery.discoveryProtocol = eprosima::fastrtps::rtps::DiscoveryProtocol_t::CLIENT;
  discovery.m_DiscoveryServers = parsed;
}

namespace fs = std::filesystem;

// The security plugins' properties for `identity` in `dir`; every file is checked here,
// so a missing one is named instead of Fast DDS's "cannot create participant".
void use_security(const std::string& dir, const std::string& identity,
                  fdds::DomainParticipantQos& qos) {
  if (identity.empty()) throw std::runtime_error("security: no identity given for " + dir);
  const fs::path root = fs::absolute(dir);
  const auto file = [&](const fs::path& path) {
    std::error_code ec;
    if (!fs::is_regular_file(path, ec)) {
      throw std::runtime_error("security: " + path.string() +
                               " is missing or unreadable (make the directory with "
                               "scripts/make-certs, see docs/deploy.md)");
    }
    return "file://" + path.string();
  };
  const fs::path own = root / identity;
  auto& p = qos.properties().properties();
  p.emplace_back("dds.sec.auth.plugin", "builtin.PKI-DH");
  p.emplace_back("dds.sec.auth.builtin.PKI-DH.identity_ca", file(root / "identity_ca.pem"));
  p.emplace_back("dds.sec.auth.builtin.PKI-DH.identity_certificate", file(own / "cert.pem"));
  p.emplace_back("dds.sec.auth.builtin.PKI-DH.private_key", file(own / "key.pem"));
  p.emplace_back("dds.sec.access.plugin", "builtin.Access-Permissions");
  p.emplace_back("dds.sec.access.builtin.Access-Permissions.permissions_ca",
                 file(root / "permissions_ca.pem"));
  p.emplace_back("dds.sec.access.builtin.Access-Permissions.governance",
                 file(root / "governance.p7s"));
  p.emplace_back("dds.sec.access.builtin.Access-Permissions.permissions",
                 file(own / "permissions.p7s"));
  p.emplace_back("dds.sec.crypto.plugin", "builtin.AES-GCM-GMAC");
}

}  // namespace

std::string resolve_security_dir(const std::string& flag) {
  if (!flag.empty()) return flag;
  if (const char* env = std::getenv("QUALM_SECURITY"); env && *env) return env;
  return "";
}

std::string security_identity(const std::string& service, const std::set<std::string>& robots) {
  return robots.size() == 1 ? service + "@" + *robots.begin() : service;
}

std::string resolve_discovery_server(const std::string& flag) {
  if (!flag.empty()) return flag;
  if (const char* env = std::getenv("QUALM_DISCOVERY_SERVER"); env && *env) return env;
  return "";
}

int resolve_domain_id(std::optional<int> flag) {
  int id = 0;
  std::string source = "default";
  if (flag) {
    id = *flag;
    source = "--domain";
  } else if (const char* env = std::getenv("QUALM_DOMAIN"); env && *env) {
    char* end = nullptr;
    const long value = std::strtol(env, &end, 10);
    if (*end != '\0') {
      throw std::runtime_error(std::string("QUALM_DOMAIN is not an integer: '") + env + "'");
    }
    id = int(value);
    source = "QUALM_DOMAIN";
  }
  // RTPS maps domain ids to UDP ports; beyond 232 the default port mapping overflows.
  if (id < 0 || id > 232) {
    throw std::runtime_error("domain id " + std::to_string(id) + " (from " + source +
                             ") is outside [0, 232]");
  }
  return id;
}

std::string resolve_qos_file(const std::string& flag) { return install::qos_file(flag); }

// Which remote participants authenticated when, and of which an endpoint was discovered
// too. Only authenticated ones count: a participant without the fleet's certificates is
// discovered too (its announcements are plain), and must not look like a stalled peer.
// Called on Fast DDS's discovery and security threads.
class Participant::PeerTracker : public fdds::DomainParticipantListener {
 public:
  void onParticipantAuthentication(
      fdds::DomainParticipant*,
      eprosima::fastrtps::rtps::ParticipantAuthenticationInfo&& info) override {
    using Status = eprosima::fastrtps::rtps::ParticipantAuthenticationInfo::AUTHENTICATION_STATUS;
    const std::string peer = key(info.guid.guidPrefix);
    std::lock_guard lock(mutex_);
    if (info.status == Status::AUTHORIZED_PARTICIPANT) {
      authenticated_.emplace(peer, std::chrono::steady_clock::now());
    } else {
      authenticated_.erase(peer);
    }
  }
  void on_participant_discovery(
      fdds::DomainParticipant*,
      eprosima::fastrtps::rtps::ParticipantDiscoveryInfo&& info) override {
    using Status = eprosima::fastrtps::rtps::ParticipantDiscoveryInfo::DISCOVERY_STATUS;
    if (info.status != Status::REMOVED_PARTICIPANT && info.status != Status::DROPPED_PARTICIPANT)
      return;
    const std::string peer = key(info.info.m_guid.guidPrefix);
    std::lock_guard lock(mutex_);
    authenticated_.erase(peer);
    with_endpoints_.erase(peer);
  }
  void on_subscriber_discovery(fdds::DomainParticipant*,
                               eprosima::fastrtps::rtps::ReaderDiscoveryInfo&& info) override {
    endpoint(info.info.guid().guidPrefix);
  }
  void on_publisher_discovery(fdds::DomainParticipant*,
                              eprosima::fastrtps::rtps::WriterDiscoveryInfo&& info) override {
    endpoint(info.info.guid().guidPrefix);
  }

  std::vector<std::string> stalled(std::chrono::seconds after) const {
    const auto now = std::chrono::steady_clock::now();
    std::vector<std::string> out;
    std::lock_guard lock(mutex_);
    for (const auto& [peer, since] : authenticated_) {
      if (now - since >= after && !with_endpoints_.count(peer)) out.push_back(peer);
    }
    return out;
  }

 private:
  static std::string key(const eprosima::fastrtps::rtps::GuidPrefix_t& prefix) {
    std::ostringstream text;
    text << prefix;
    return text.str();
  }
  void endpoint(const eprosima::fastrtps::rtps::GuidPrefix_t& prefix) {
    const std::string peer = key(prefix);
    std::lock_guard lock(mutex_);
    with_endpoints_.insert(peer);
  }

  mutable std::mutex mutex_;
  std::map<std::string, std::chrono::steady_clock::time_point> authenticated_;
  std::set<std::string> with_endpoints_;
};

std::vector<std::string> Participant::stalled_peers(std::chrono::seconds after) const {
  return peers_ ? peers_->stalled(after) : std::vector<std::string>{};
}

Participant::Participant(const ParticipantOptions& options)
    : domain_id_(options.domain_id), qos_file_(resolve_qos_file(options.qos_file)) {
  load_profiles_once(qos_file_);
  // Fast DDS logs errors only by default; $QUALM_FASTDDS_LOG=warning (or info) shows more
  // of what it does, e.g. why a secure participant is not authenticated.
  if (const char* level = std::getenv("QUALM_FASTDDS_LOG")) {
    using eprosima::fastdds::dds::Log;
    const std::string l = level;
    Log::SetVerbosity(l == "info"      ? Log::Kind::Info
                      : l == "warning" ? Log::Kind::Warning
                                       : Log::Kind::Error);
  }
  auto* factory = fdds::DomainParticipantFactory::get_instance();
  fdds::DomainParticipantQos qos;
  if (factory->get_participant_qos_from_profile(options.participant_profile, qos) !=
      ReturnCode::RETCODE_OK) {
    throw std::runtime_error("participant profile '" + options.participant_profile +
                             "' is not in " + qos_file_);
  }
  qos.name(options.name);
  const std::string servers = resolve_discovery_server(options.discovery_server);
  if (!servers.empty()) use_discovery_servers(servers, qos);
  const std::string security = resolve_security_dir(options.security_dir);
  if (!security.empty()) use_security(security, options.identity, qos);
  if (!security.empty()) peers_ = std::make_unique<PeerTracker>();
  // The tracker hears discovery only (StatusMask::none(): no entity's status goes to it).
  participant_ =
      factory->create_participant(domain_id_, qos, peers_.get(), fdds::StatusMask::none());
  if (!participant_) {
    throw std::runtime_error(
        "cannot create a DDS participant on domain " + std::to_string(domain_id_) +
        (servers.empty() ? "" : " as a client of discovery server " + servers) +
        (security.empty() ? ""
                          : " with identity " + options.identity + " of " + security +
                                " (Fast DDS's log above says why: an expired or foreign "
                                "certificate, or permissions not for this domain)"));
  }
  // The robot filter, for this participant's filtered readers and for its writers to
  // evaluate the filters of other processes' readers (services/common/robot_filter.hpp).
  if (participant_->register_content_filter_factory(
          kRobotFilterClass, &RobotFilterFactory::instance()) != ReturnCode::RETCODE_OK) {
    spdlog::warn("dds: cannot register the robot filter on domain {}", domain_id_);
  }
  fdds::PublisherQos publisher_qos = fdds::PUBLISHER_QOS_DEFAULT;
  fdds::SubscriberQos subscriber_qos = fdds::SUBSCRIBER_QOS_DEFAULT;
  if (!security.empty()) {
    // The partitions the permissions grant (scripts/make-certs): the robots' own, or "*".
    if (options.robots.empty()) {
      publisher_qos.partition().push_back("*");
      subscriber_qos.partition().push_back("*");
    }
    for (const auto& robot : options.robots) {
      publisher_qos.partition().push_back(robot.c_str());
      subscriber_qos.partition().push_back(robot.c_str());
    }
  }
  publisher_ = participant_->create_publisher(publisher_qos);
  subscriber_ = participant_->create_subscriber(subscriber_qos);
  if (!publisher_ || !subscriber_) {
    participant_->delete_contained_entities();
    factory->delete_participant(participant_);
    throw std::runtime_error("cannot create the DDS publisher/subscriber on domain " +
                             std::to_string(domain_id_));
  }
}

Participant::~Participant() {
  if (!participant_) return;
  const auto deadline = std::chrono::steady_clock::now() + std::chrono::seconds(2);
  for (auto* writer : writers_) {
    const auto left = std::chrono::duration_cast<std::chrono::nanoseconds>(
                          deadline - std::chrono::steady_clock::now())
                          .count();
    if (left <= 0) break;
    writer->wait_for_acknowledgments(
        eprosima::fastrtps::Duration_t(int32_t(left / 1000000000), uint32_t(left % 1000000000)));
  }
  // Empty each writer's history before deleting it. Fast DDS 2.9's RTPSWriter::deinit
  // releases the history's changes while the participant's event thread may be sending
  // that writer's periodic heartbeat, which then loops forever over a released change
  // holding the writer's mutex (eProsima/Fast-DDS#4076, fixed after the 2.9 series).
  // clear_history removes the changes under that mutex, so deinit finds nothing to race on.
  for (auto* writer : writers_) {
    std::size_t removed = 0;
    writer->clear_history(&removed);
  }
  if (participant_->delete_contained_entities() != ReturnCode::RETCODE_OK) {
    spdlog::warn("dds: delete_contained_entities failed on domain {}", domain_id_);
  }
  if (fdds::DomainParticipantFactory::get_instance()->delete_participant(participant_) !=
      ReturnCode::RETCODE_OK) {
    spdlog::warn("dds: delete_participant failed on domain {}", domain_id_);
  }
}

fdds::Topic* Participant::find_or_create_topic(const std::string& name, fdds::TopicDataType* type) {
  fdds::TypeSupport support(type);  // owns `type` from here on
  const std::string type_name = support.get_type_name();
  if (!participant_->find_type(type_name)) {
    if (support.register_type(participant_) != ReturnCode::RETCODE_OK) {
      throw std::runtime_error("cannot register DDS type " + type_name);
    }
  }
  if (auto* existing = participant_->lookup_topicdescription(name)) {
    auto* topic = dynamic_cast<fdds::Topic*>(existing);
    if (!topic) throw std::runtime_error("DDS name " + name + " is not a topic");
    return topic;
  }
  auto* topic = participant_->create_topic(name, type_name, fdds::TOPIC_QOS_DEFAULT);
  if (!topic) throw std::runtime_error("cannot create DDS topic " + name);
  return topic;
}

fdds::DataWriter* Participant::create_writer(fdds::Topic* topic, const std::string& profile) {
  fdds::DataWriterQos qos;
  if (publisher_->get_datawriter_qos_from_profile(profile, qos) != ReturnCode::RETCODE_OK) {
    throw std::runtime_error("data_writer profile '" + profile + "' is not in " + qos_file_);
  }
  // Room at the writer for the content filter of every robot-filtered reader of a large
  // fleet (make_robot_reader); Fast DDS's default room is 32 readers.
  qos.writer_resource_limits().reader_filters_allocation =
      eprosima::fastrtps::ResourceLimitedContainerConfig(0, 1024, 1);
  auto* writer = publisher_->create_datawriter(topic, qos);
  if (!writer) {
    throw std::runtime_error("cannot create a DDS writer on " + topic->get_name() +
                             " with profile " + profile);
  }
  writers_.push_back(writer);
  return writer;
}

fdds::TopicDescription* Participant::robot_filtered(fdds::Topic* topic,
                                                    const std::set<std::string>& robots) {
  // A content filtered topic takes at most 100 parameters (one per robot).
  if (robots.empty() || robots.size() > 100) return topic;
  std::string name = topic->get_name() + "|robot_id=";
  std::vector<std::string> parameters;
  for (const auto& robot : robots) {
    name += (parameters.empty() ? "" : ",") + robot;
    parameters.push_back(robot);
  }
  if (auto* existing = participant_->lookup_topicdescription(name)) return existing;
  auto* filtered = participant_->create_contentfilteredtopic(name, topic, kRobotFilterExpression,
                                                             parameters, kRobotFilterClass);
  if (!filtered) {
    spdlog::warn("dds: cannot filter {} by robot; reading every robot's samples",
                 topic->get_name());
    return topic;
  }
  return filtered;
}

fdds::DataReader* Participant::create_reader(fdds::TopicDescription* topic,
                                             const std::string& profile) {
  fdds::DataReaderQos qos;
  if (subscriber_->get_datareader_qos_from_profile(profile, qos) != ReturnCode::RETCODE_OK) {
    throw std::runtime_error("data_reader profile '" + profile + "' is not in " + qos_file_);
  }
  auto* reader = subscriber_->create_datareader(topic, qos);
  if (!reader) {
    throw std::runtime_error("cannot create a DDS reader on " + topic->get_name() +
                             " with profile " + profile);
  }
  return reader;
}

std::string Participant::writer_profile(QosKind kind) {
  return kind == QosKind::Stream ? "qualm.stream.writer" : "qualm.state.writer";
}

std::string Participant::reader_profile(QosKind kind) {
  return kind == QosKind::Stream ? "qualm.stream.reader" : "qualm.state.reader";
}

}  // namespace qualm::dds

// The DDS layer: a participant on a domain with Qualm's QoS profiles, and typed
// writers and readers for the topics in topics.hpp. Every Fast DDS return code is
// checked; creation failures throw std::runtime_error saying what failed and where.
//
// Ownership: a Participant owns every entity it creates; Writers and Readers are
// non-owning handles that must not outlive it. The destructor deletes all contained
// entities, then the participant.
// Thread-safety: write() and take() may be called from any thread (Fast DDS entities
// are thread-safe); creating entities is not synchronised, do it from one thread.
#pragma once

#include "services/common/topics.hpp"

#include <fastdds/dds/domain/DomainParticipant.hpp>
#include <fastdds/dds/publisher/DataWriter.hpp>
#include <fastdds/dds/publisher/Publisher.hpp>
#include <fastdds/dds/subscriber/DataReader.hpp>
#include <fastdds/dds/subscriber/SampleInfo.hpp>
#include <fastdds/dds/subscriber/Subscriber.hpp>
#include <fastdds/dds/topic/Topic.hpp>

#include <chrono>
#include <cstdint>
#include <memory>
#include <optional>
#include <set>
#include <string>
#include <vector>

namespace qualm::dds {

/// The domain id to use: `flag` if given, else $QUALM_DOMAIN, else 0.
/// Throws std::runtime_error if the value is not an integer in [0, 232].
int resolve_domain_id(std::optional<int> flag = std::nullopt);

/// The QoS profile file: `flag` if non-empty, else $QUALM_QOS_FILE, else the shipped one
/// (install::qos_file: an installed prefix's share/qualm/qos/qualm.xml, or the source
/// tree's services/qos/qualm.xml).
std::string resolve_qos_file(const std::string& flag = "");

/// The Fast DDS discovery servers to use as a client: `flag` if non-empty, else
/// $QUALM_DISCOVERY_SERVER, else "" (multicast discovery). A comma list of `host:port`;
/// the position in the list is the server id (`fastdds discovery -i <id>`), and an empty
/// entry skips an id, as in Fast DDS's ROS_DISCOVERY_SERVER (which uses ';').
std::string resolve_discovery_server(const std::string& flag = "");

/// DDS Security's directory (made by scripts/make-certs): `flag` if non-empty, else
/// $QUALM_SECURITY, else "" (security off).
std::string resolve_security_dir(const std::string& flag = "");

/// The identity (a directory of the security dir) of `service` ("policy", "robot", ...)
/// serving `robots`: "policy@robot-1" for one robot, "policy" for several or all, which
/// scripts/make-certs grants every robot's partition.
std::string security_identity(const std::string& service, const std::set<std::string>& robots);

struct ParticipantOptions {
  int domain_id = 0;
  std::string qos_file;  // empty: resolve_qos_file()
  std::string participant_profile = "qualm.participant";
  std::string name = "qualm";  // shown in discovery tools
  // Discovery servers (see resolve_discovery_server); empty: $QUALM_DISCOVERY_SERVER, and
  // when that is unset too, the profile's discovery (multicast by default).
  std::string discovery_server;
  // DDS Security (Fast DDS's builtin PKI-DH, Access-Permissions and AES-GCM-GMAC plugins)
  // with the files in `security_dir` (see resolve_security_dir; empty: off). `identity`
  // is the participant's directory in it (see security_identity). In a secure domain the
  // participant's publisher and subscriber are in the partitions named after `robots`
  // ("*" when empty), the partitions its permissions grant: robot 1's services can
  // neither publish nor read robot 2's samples.
  std::string security_dir;
  std::string identity;
  std::set<std::string> robots;
};

/// Writes samples of one topic type. Non-owning; valid while its Participant lives.
template <typename T>
class Writer {
 public:
  Writer() = default;
  explicit Writer(eprosima::fastdds::dds::DataWriter* writer) : writer_(writer) {}

  /// Publishes `sample`. Returns false (and the caller decides what to count or log)
  /// when Fast DDS refuses it, e.g. when a reliable history stays full too long.
  bool write(const T& sample) { return writer_ && writer_->write(const_cast<T*>(&sample)); }

  /// Blocks until every matched reliable reader acknowledged what was written, or the
  /// timeout passes; false on timeout.
  bool wait_for_acknowledgments(std::chrono::milliseconds timeout) const {
    const auto ns = std::chrono::nanoseconds(timeout).count();
    return writer_ && writer_->wait_for_acknowledgments(eprosima::fastrtps::Duration_t(
                          std::int32_t(ns / 1000000000), std::uint32_t(ns % 1000000000))) ==
                          eprosima::fastrtps::types::ReturnCode_t::RETCODE_OK;
  }

  /// Number of readers currently matched (discovery has completed with them).
  int matched_readers() const { return matched_status().current_count; }
  /// Readers ever matched, a count that only grows: a change means a reader (re)joined,
  /// e.g. a restarted service that missed what was written before it came.
  int readers_ever_matched() const { return matched_status().total_count; }
  eprosima::fastdds::dds::DataWriter* raw() const { return writer_; }

 private:
  eprosima::fastdds::dds::PublicationMatchedStatus matched_status() const;
  eprosima::fastdds::dds::DataWriter* writer_ = nullptr;
};

/// Takes samples of one topic type. Non-owning; valid while its Participant lives.
template <typename T>
class Reader {
 public:
  Reader() = default;
  explicit Reader(eprosima::fastdds::dds::DataReader* reader) : reader_(reader) {}

  /// Takes every valid sample available now (disposals and unregistrations are skipped).
  std::vector<T> take() {
    std::vector<T> out;
    if (!reader_) return out;
    eprosima::fastdds::dds::SampleInfo info;
    T sample;
    while (reader_->take_next_sample(&sample, &info) == ReturnCode::RETCODE_OK) {
      if (info.valid_data) out.push_back(std::move(sample));
    }
    return out;
  }

  int matched_writers() const { return matched_status().current_count; }
  /// Writers ever matched (only grows; see Writer::readers_ever_matched).
  int writers_ever_matched() const { return matched_status().total_count; }
  eprosima::fastdds::dds::DataReader* raw() const { return reader_; }

 private:
  eprosima::fastdds::dds::SubscriptionMatchedStatus matched_status() const;
  using ReturnCode = eprosima::fastrtps::types::ReturnCode_t;
  eprosima::fastdds::dds::DataReader* reader_ = nullptr;
};

/// One DomainParticipant with a publisher and a subscriber, topics created on demand.
class Participant {
 public:
  /// Loads the QoS file (once per process per path) and joins `options.domain_id`, as a
  /// discovery-server client when servers are configured. Throws std::runtime_error if
  /// the server list does not parse or the participant cannot be created.
  explicit Participant(const ParticipantOptions& options);
  /// Gives each writer up to 2 s to have its samples acknowledged (so an episode's end
  /// event is not lost when a robot exits right after it), then deletes every entity.
  ~Participant();
  Participant(const Participant&) = delete;
  Participant& operator=(const Participant&) = delete;

  /// A writer on T's topic (or `topic_name`, for tools and benchmarks) with T's writer
  /// profile from the QoS file.
  template <typename T>
  Writer<T> make_writer(const std::string& topic_name = TopicTraits<T>::name) {
    auto* topic = topic_for<T>(topic_name);
    return Writer<T>(create_writer(topic, writer_profile(TopicTraits<T>::qos)));
  }

  /// A reader on T's topic (or `topic_name`) with T's reader profile from the QoS file,
  /// or the data_reader profile named `profile` (e.g. "qualm.stream.recorder").
  template <typename T>
  Reader<T> make_reader(const std::string& topic_name = TopicTraits<T>::name,
                        const std::string& profile = "") {
    auto* topic = topic_for<T>(topic_name);
    return Reader<T>(
        create_reader(topic, profile.empty() ? reader_profile(TopicTraits<T>::qos) : profile));
  }

  /// A reader of T's topic (a robot topic: its first member is robot_id) that receives
  /// only the samples of `robots`, every sample when `robots` is empty (or holds more than
  /// 100); profile as make_reader. The filter (robot_filter.hpp) is evaluated by the
  /// writers before sending: a service of one robot neither receives nor deserializes the
  /// rest of the fleet's images and chunks, so the fleet's traffic grows with its size,
  /// not with its square. Callers still check robot_id: a writer that does not filter
  /// (another vendor) sends everything.
  template <typename T>
  Reader<T> make_robot_reader(const std::set<std::string>& robots,
                              const std::string& profile = "") {
    auto* topic = topic_for<T>(TopicTraits<T>::name);
    return Reader<T>(
        create_reader(robot_filtered(topic, robots),
                      profile.empty() ? reader_profile(TopicTraits<T>::qos) : profile));
  }

  int domain_id() const { return domain_id_; }
  /// True when the participant runs DDS Security (ParticipantOptions::security_dir).
  bool secure() const { return static_cast<bool>(peers_); }

  /// With DDS Security, the remote participants (GUID prefixes) authenticated at least
  /// `after` ago of which this one has learned no endpoint at all (participants refused
  /// authentication never count). Every Qualm participant
  /// has endpoints, so such a peer is one Fast DDS 2.9 left half-joined: in about 40
  /// two-robot `qualm demo --secure` start-ups, 5 had a pair of participants that never
  /// matched, with no error on either side. A new participant (a restarted service) joins
  /// it anew; see StalledPeerWatch. Empty without security.
  std::vector<std::string> stalled_peers(std::chrono::seconds after) const;
  eprosima::fastdds::dds::DomainParticipant* raw() const { return participant_; }

 private:
  // The generated type, except that a payload Fast CDR throws on (a peer's bytes that are
  // not CDR, e.g. a bad encapsulation header) fails to deserialize instead of throwing
  // out of Fast DDS, where it would end the receiving thread or wedge the reader.
  template <typename Generated>
  class NonThrowingType : public Generated {
   public:
    bool deserialize(eprosima::fastrtps::rtps::SerializedPayload_t* payload, void* data) override {
      try {
        return Generated::deserialize(payload, data);
      } catch (const std::exception&) {
        return false;
      }
    }
  };
  template <typename T>
  eprosima::fastdds::dds::Topic* topic_for(const std::string& name) {
    return find_or_create_topic(name, new NonThrowingType<typename TopicTraits<T>::PubSubType>());
  }
  // Takes ownership of `type` (registered once per type name, else deleted).
  eprosima::fastdds::dds::Topic* find_or_create_topic(const std::string& name,
                                                      eprosima::fastdds::dds::TopicDataType* type);
  eprosima::fastdds::dds::DataWriter* create_writer(eprosima::fastdds::dds::Topic* topic,
                                                    const std::string& profile);
  eprosima::fastdds::dds::DataReader* create_reader(eprosima::fastdds::dds::TopicDescription* topic,
                                                    const std::string& profile);
  // `topic` restricted to samples whose robot_id is one of `robots` (created once per
  // topic and set); `topic` itself when `robots` is empty or cannot be expressed.
  eprosima::fastdds::dds::TopicDescription* robot_filtered(eprosima::fastdds::dds::Topic* topic,
                                                           const std::set<std::string>& robots);
  static std::string writer_profile(QosKind kind);
  static std::string reader_profile(QosKind kind);

  class PeerTracker;  // a DomainParticipantListener, for stalled_peers()

  int domain_id_ = 0;
  std::string qos_file_;
  std::unique_ptr<PeerTracker> peers_;  // secure participants only
  eprosima::fastdds::dds::DomainParticipant* participant_ = nullptr;
  eprosima::fastdds::dds::Publisher* publisher_ = nullptr;
  eprosima::fastdds::dds::Subscriber* subscriber_ = nullptr;
  std::vector<eprosima::fastdds::dds::DataWriter*> writers_;
};

template <typename T>
eprosima::fastdds::dds::PublicationMatchedStatus Writer<T>::matched_status() const {
  eprosima::fastdds::dds::PublicationMatchedStatus status;  // zero counts if unavailable
  if (writer_) writer_->get_publication_matched_status(status);
  return status;
}

template <typename T>
eprosima::fastdds::dds::SubscriptionMatchedStatus Reader<T>::matched_status() const {
  eprosima::fastdds::dds::SubscriptionMatchedStatus status;  // zero counts if unavailable
  if (reader_) reader_->get_subscription_matched_status(status);
  return status;
}

}  // namespace qualm::dds

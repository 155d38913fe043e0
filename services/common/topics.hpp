// Qualm's topics as C++: the generated types (idl/qualm.idl), each type's topic name
// and QoS profile, the topic-version check, and small helpers shared by services.
#pragma once

#include "idl/qualm.h"
#include "idl/qualmPubSubTypes.h"

#include <cstdint>
#include <string>

namespace qualm::dds {

/// The QoS profile pair (writer and reader) in services/qos/qualm.xml a topic uses.
enum class QosKind { Stream, State };

/// Per-type topic facts: the generated PubSubType, the topic name and the QoS kind.
template <typename T>
struct TopicTraits;

#define QUALM_TOPIC(Type, topic_name, qos_kind)     \
  template <>                                       \
  struct TopicTraits<topics::Type> {                \
    using PubSubType = topics::Type##PubSubType;    \
    static constexpr const char* name = topic_name; \
    static constexpr QosKind qos = qos_kind;        \
  }

QUALM_TOPIC(Observation, "qualm/observation", QosKind::Stream);
QUALM_TOPIC(PolicyOutput, "qualm/policy_output", QosKind::Stream);
QUALM_TOPIC(Uncertainty, "qualm/uncertainty", QosKind::State);
QUALM_TOPIC(FailureAlert, "qualm/failure_alert", QosKind::State);
QUALM_TOPIC(EpisodeEvent, "qualm/episode_event", QosKind::State);
QUALM_TOPIC(ServiceStatus, "qualm/service_status", QosKind::State);
#undef QUALM_TOPIC

/// Whether a received sample speaks this build's topic version. Every Qualm message
/// has a `version` member; readers drop (and count) samples for which this is false.
template <typename T>
bool has_current_version(const T& sample) {
  return sample.version() == topics::TOPIC_VERSION;
}

/// Nanoseconds since the Unix epoch (system clock), for message stamps.
std::uint64_t now_ns();

/// "success" | "failure" | "aborted" | "none".
const char* outcome_name(topics::Outcome outcome);

}  // namespace qualm::dds

// Where a Qualm program finds the files it ships with: the QoS profiles, the dashboard's
// web pages, the scene files and the shipped models. One place, so every service and
// tool resolves a default alike, from a source tree and from an installed prefix.
//
// Each default is resolved in this order; the first that applies wins:
//   1. the explicit flag (an argument to these functions; empty means not given);
//   2. the file's own variable, where it has one ($QUALM_QOS_FILE);
//   3. $QUALM_DATA_DIR: a data directory in the installed layout (below);
//   4. $QUALM_SOURCE_DIR: a source tree (scripts/demo and the tests set it);
//   5. <exe>/../share/qualm, when that directory exists: an installed prefix, found from
//      the running executable (/proc/self/exe), so a prefix works wherever it is moved;
//   6. the source tree this binary was compiled from (a build tree's binaries).
//
// Installed layout (<prefix>/share/qualm)   Source tree
//   qos/qualm.xml                            services/qos/qualm.xml
//   web/                                     web/
//   scenes/                                  scenes/
//   models/                                  models/
//
// Nothing here checks that a file exists: the caller opens it and says what is missing;
// data_root() names the origin for that message.
// Thread-safety: every function may be called from any thread.
#pragma once

#include <string>

namespace qualm::install {

/// The data directory the defaults below come from.
struct DataRoot {
  std::string dir;           // absolute, or as given in the environment
  bool source_tree = false;  // source layout (qos under services/qos/) vs installed layout
  std::string origin;        // "$QUALM_DATA_DIR", "$QUALM_SOURCE_DIR", "installed", "build"
};

/// Resolved once per process (steps 3-6 above).
const DataRoot& data_root();

/// The QoS profile file: `flag`, else $QUALM_QOS_FILE, else the data root's.
std::string qos_file(const std::string& flag = "");
/// The dashboard's static pages (index.html, js/, css/, node_modules/uplot/).
std::string web_root(const std::string& flag = "");
/// The scene, task and shift files (catalog.json, suite_*.json, shift_*.json).
std::string scene_dir(const std::string& flag = "");
/// A shipped model file by name, e.g. model_file("flow-kp3.calibration.json").
std::string model_file(const std::string& name);

/// The model the services and tools use when no --model is given, and the one the
/// deploy/ units serve.
inline constexpr const char* kDeployedModel = "flow-kp3";
/// model_file("<kDeployedModel>.qvla").
std::string deployed_model_file();

/// scripts/make-certs (installed as share/qualm/scripts/make-certs), which makes a DDS
/// Security directory.
std::string make_certs_script();

/// The executable of the service `name` ("policy", "uncertainty", "robot", "storage",
/// "dashboard") beside this program: <exe dir>/qualm-<name> in an installed prefix,
/// <build>/services/<name>/qualm-<name> in a build tree.
std::string service_binary(const std::string& name);

}  // namespace qualm::install

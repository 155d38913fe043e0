#include "install/paths.hpp"

#include <cstdlib>
#include <filesystem>
#include <system_error>

namespace qualm::install {
namespace {

namespace fs = std::filesystem;

const char* env(const char* name) {
  const char* value = std::getenv(name);
  return value && *value ? value : nullptr;
}

// The running executable, symlinks resolved (a /usr/local/bin link to a prefix still
// finds the prefix's share/). Empty if /proc is not mounted.
fs::path executable() {
  std::error_code ec;
  const fs::path exe = fs::canonical("/proc/self/exe", ec);
  return ec ? fs::path() : exe;
}

DataRoot resolve_root() {
  if (const char* dir = env("QUALM_DATA_DIR")) return {dir, false, "$QUALM_DATA_DIR"};
  if (const char* dir = env("QUALM_SOURCE_DIR")) return {dir, true, "$QUALM_SOURCE_DIR"};
  if (const fs::path exe = executable(); !exe.empty()) {
    std::error_code ec;
    const fs::path share = exe.parent_path() / QUALM_DATA_FROM_BIN;
    if (fs::is_directory(share, ec))
      return {fs::weakly_canonical(share).string(), false, "installed"};
  }
  return {QUALM_SOURCE_TREE, true, "build"};
}

std::string under_root(const char* installed, const char* source) {
  const DataRoot& root = data_root();
  return (fs::path(root.dir) / (root.source_tree ? source : installed)).string();
}

}  // namespace

const DataRoot& data_root() {
  static const DataRoot root = resolve_root();
  return root;
}

std::string qos_file(const std::string& flag) {
  if (!flag.empty()) return flag;
  if (const char* file = env("QUALM_QOS_FILE")) return file;
  return under_root("qos/qualm.xml", "services/qos/qualm.xml");
}

std::string web_root(const std::string& flag) {
  return flag.empty() ? under_root("web", "web") : flag;
}

std::string scene_dir(const std::string& flag) {
  return flag.empty() ? under_root("scenes", "scenes") : flag;
}

std::string model_file(const std::string& name) {
  return (fs::path(under_root("models", "models")) / name).string();
}

std::string make_certs_script() { return under_root("scripts/make-certs", "scripts/make-certs"); }

std::string deployed_model_file() { return model_file(std::string(kDeployedModel) + ".qvla"); }

std::string service_binary(const std::string& name) {
  const fs::path exe = executable();
  const std::string file = "qualm-" + name;
  std::error_code ec;
  if (!exe.empty() && fs::is_regular_file(exe.parent_path() / file, ec))
    return (exe.parent_path() / file).string();
  // A build tree: tools/qualm and services/<name>/qualm-<name> under one build directory.
  const fs::path build = exe.empty() ? fs::path(".") : exe.parent_path().parent_path();
  return (build / "services" / name / file).string();
}

}  // namespace qualm::install

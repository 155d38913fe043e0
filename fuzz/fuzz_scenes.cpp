// Fuzz target: the scene library (sim/scene.hpp): catalogue, suite and shift files. The
// scratch directory holds a copy of the shipped scenes/; the input's first byte picks the
// file it replaces (in sorted order: catalog.json, shift_*.json, suite_*.json), the rest
// is that file's new content. A library that loads must then resolve every suite with
// no shift, each shift alone and all shifts at once, for every task, and digest each.
#include "fuzz/fuzz_support.hpp"
#include "sim/scene.hpp"

#include <algorithm>
#include <stdexcept>
#include <vector>

namespace {

struct SceneFile {
  std::filesystem::path path;
  std::string original;
};

std::vector<SceneFile>& scene_files() {
  static std::vector<SceneFile> files = [] {
    std::vector<SceneFile> out;
    const auto dir = qualm::fuzz::scratch_dir() / "scenes";
    std::filesystem::create_directories(dir);
    for (const auto& e : std::filesystem::directory_iterator(QUALM_FUZZ_SOURCE_DIR "/scenes")) {
      if (e.path().extension() != ".json") continue;
      const auto copy = dir / e.path().filename();
      out.push_back({copy, qualm::fuzz::read_file(e.path())});
      qualm::fuzz::write_file(copy, out.back().original);
    }
    std::sort(out.begin(), out.end(), [](auto& a, auto& b) { return a.path < b.path; });
    return out;
  }();
  return files;
}

void resolve_everything(const qualm::sim::SceneLibrary& library) {
  const auto shifts = library.shifts();
  std::string all;
  for (const auto& s : shifts) all += (all.empty() ? "" : "+") + s;
  for (const auto& suite : library.suites()) {
    std::vector<std::string> names = {suite};
    for (const auto& s : shifts) names.push_back(suite + "-" + s);
    if (!all.empty()) names.push_back(suite + "-" + all);
    const int tasks = library.num_tasks(suite);
    for (const auto& name : names) {
      (void)library.digest(name);
      for (int t = 0; t < tasks; ++t) {
        const auto scene = library.scene(name, t);
        for (const auto& r : scene.regions) (void)scene.region_center(r);
      }
    }
  }
}

}  // namespace

extern "C" int LLVMFuzzerTestOneInput(const std::uint8_t* data, std::size_t size) {
  if (size < 1) return 0;
  auto& files = scene_files();
  SceneFile& target = files[data[0] % files.size()];
  qualm::fuzz::write_file(target.path, qualm::fuzz::as_text(data + 1, size - 1));
  try {
    const qualm::sim::SceneLibrary library(target.path.parent_path().string());
    resolve_everything(library);
  } catch (const std::exception&) {
    // Refused with a message naming the file and the field: the loader's answer.
  }
  qualm::fuzz::write_file(target.path, target.original);
  return 0;
}

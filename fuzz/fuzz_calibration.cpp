// Fuzz target: the calibration file parser (uq/calibration.hpp, load_calibration) the
// uncertainty service and the offline tools read. The input is the file. A file that
// loads is looked up (thresholds, references, the fused detector), then written back and
// read again: save_calibration's output must load to the same thresholds and references.
#include "fuzz/fuzz_support.hpp"
#include "uq/calibration.hpp"

#include <cmath>
#include <stdexcept>
#include <vector>

extern "C" int LLVMFuzzerTestOneInput(const std::uint8_t* data, std::size_t size) {
  namespace qu = qualm::uq;
  const auto path = qualm::fuzz::scratch_dir() / "fuzz.calibration.json";
  const auto copy = qualm::fuzz::scratch_dir() / "saved.calibration.json";
  qualm::fuzz::write_file(path, qualm::fuzz::as_text(data, size));
  qu::Calibration c;
  try {
    c = qu::load_calibration(path.string());
  } catch (const std::exception&) {
    return 0;  // refused with a message naming the file and the field
  }
  for (const auto& t : c.thresholds) {
    (void)c.find(t.method, t.samples, t.sigma, t.alpha, c.model_id, t.window);
    (void)c.has_method(t.method);
    try {
      if (auto fusion = c.fusion_for({"perturbation", "sampling", "consistency"}, t.samples,
                                     t.sigma, t.window, c.model_id)) {
        const std::vector<double> probe(fusion->members().size(), 0.5);
        (void)fusion->statistic(probe);
      }
    } catch (const std::invalid_argument&) {
    }
  }
  qu::save_calibration(c, copy.string());
  const auto again = qu::load_calibration(copy.string());
  if (again.model_id != c.model_id || again.thresholds.size() != c.thresholds.size() ||
      again.references.size() != c.references.size() || again.fusion != c.fusion)
    __builtin_trap();
  for (std::size_t i = 0; i < c.references.size(); ++i) {
    if (again.references[i].method != c.references[i].method ||
        again.references[i].scores != c.references[i].scores)
      __builtin_trap();
  }
  for (std::size_t i = 0; i < c.thresholds.size(); ++i) {
    const auto &a = c.thresholds[i], &b = again.thresholds[i];
    const bool same_delta = a.delta == b.delta || (std::isnan(a.delta) && std::isnan(b.delta));
    if (a.method != b.method || a.samples != b.samples || a.window != b.window || a.n != b.n ||
        !same_delta)
      __builtin_trap();
  }
  return 0;
}

// Fuzz target: the per-robot settings file (services/common/robot_config.hpp,
// read_robot_config) that the policy and uncertainty services read. The input is the file.
#include "fuzz/fuzz_support.hpp"
#include "services/common/robot_config.hpp"

#include <stdexcept>

extern "C" int LLVMFuzzerTestOneInput(const std::uint8_t* data, std::size_t size) {
  const auto path = qualm::fuzz::scratch_dir() / "robot-config.json";
  qualm::fuzz::write_file(path, qualm::fuzz::as_text(data, size));
  try {
    const auto config = qualm::dds::read_robot_config(path.string());
    for (const auto& [robot, settings] : config.robots) {
      const auto& s = config.settings_for(robot);
      // Checked on load (K >= 1, sigma >= 0, window >= 1): no reader may see otherwise.
      if ((s.samples && *s.samples < 1) || (s.window && *s.window < 1) ||
          (s.sigma && !(*s.sigma >= 0)))
        __builtin_trap();
      (void)settings;
    }
    (void)config.settings_for("no-such-robot");
  } catch (const std::exception&) {
    // Refused with a message naming the file and the field.
  }
  return 0;
}

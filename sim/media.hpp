// Writing what the cameras see: side-by-side frames (agent view | wrist) with the
// instruction underneath, as MP4 (OpenCV, mp4v), PNG frames or a PNG strip.
#pragma once

#include <string>
#include <vector>

#include "sim/episode.hpp"

namespace qualm::sim {

/// An RGB frame: both cameras side by side, with a caption band when caption is true.
Rgb8Image compose_frame(const Observation& obs, bool caption = true);

/// Writes frames as an MP4 (path ends in .mp4) or as frame_NNNN.png files in directory
/// `path` (created if missing). Throws std::runtime_error if a file cannot be written.
void write_video(const std::string& path, const std::vector<Rgb8Image>& frames, double fps = 20.0);

/// Stacks images vertically into one PNG. Throws std::runtime_error on failure.
void write_png_strip(const std::string& path, const std::vector<Rgb8Image>& images);

/// Writes one RGB image as PNG.
void write_png(const std::string& path, const Rgb8Image& image);

}  // namespace qualm::sim

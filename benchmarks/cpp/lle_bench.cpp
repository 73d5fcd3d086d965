// Times kam3k/laser_line_extraction's LineExtraction on the scans of a file, for
// benchmarks/bench_cpp_extractor.py. Input (text): n_scans n_beams, the n_beams bearings, then
// n_scans rows of n_beams ranges (0 for no return). Output: one line per repeat, the scans per
// second of extracting every scan once, and last the mean number of lines per scan.
#include <chrono>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <vector>

#include "laser_line_extraction/line_extraction.h"

int main(int argc, char** argv) {
  if (argc != 3) {
    std::fprintf(stderr, "usage: lle_bench SCANS_FILE REPEATS\n");
    return 2;
  }
  std::FILE* in = std::fopen(argv[1], "r");
  if (!in) {
    std::perror(argv[1]);
    return 2;
  }
  const int repeats = std::atoi(argv[2]);
  std::size_t n_scans = 0, n_beams = 0;
  if (std::fscanf(in, "%zu %zu", &n_scans, &n_beams) != 2) return 2;
  std::vector<double> bearings(n_beams), cos_b(n_beams), sin_b(n_beams);
  std::vector<unsigned int> indices(n_beams);
  for (std::size_t i = 0; i < n_beams; ++i) {
    if (std::fscanf(in, "%lf", &bearings[i]) != 1) return 2;
    cos_b[i] = std::cos(bearings[i]);
    sin_b[i] = std::sin(bearings[i]);
    indices[i] = static_cast<unsigned int>(i);
  }
  std::vector<std::vector<double>> scans(n_scans, std::vector<double>(n_beams));
  for (auto& scan : scans)
    for (auto& r : scan)
      if (std::fscanf(in, "%lf", &r) != 1) return 2;
  std::fclose(in);

  // the parameters line_extraction_ros.cpp reads, at its defaults
  line_extraction::LineExtraction le;
  le.setBearingVariance(1e-3 * 1e-3);
  le.setRangeVariance(0.02 * 0.02);
  le.setLeastSqAngleThresh(1e-4);
  le.setLeastSqRadiusThresh(1e-4);
  le.setMaxLineGap(0.4);
  le.setMinLineLength(0.5);
  le.setMinRange(0.4);
  le.setMaxRange(10000.0);
  le.setMinSplitDist(0.05);
  le.setOutlierDist(0.05);
  le.setMinLinePoints(9);
  le.setCachedData(bearings, cos_b, sin_b, indices);

  std::size_t lines_total = 0;
  for (int rep = 0; rep <= repeats; ++rep) {  // repeat 0 warms the caches and is not printed
    lines_total = 0;
    const auto start = std::chrono::steady_clock::now();
    for (const auto& scan : scans) {
      std::vector<line_extraction::Line> lines;
      le.setRangeData(scan);
      le.extractLines(lines);
      lines_total += lines.size();
    }
    const double s = std::chrono::duration<double>(std::chrono::steady_clock::now() - start).count();
    if (rep > 0) std::printf("%.3f\n", static_cast<double>(n_scans) / s);
  }
  std::printf("lines %.3f\n", static_cast<double>(lines_total) / static_cast<double>(n_scans));
  return 0;
}

// Argmax of a logits volume along fixed rays (the env's LiDAR rig read-out, envs/readout.py).
//
// logits [B, Z, H, W]; per ray n its waypoints in voxel-index coordinates are
//   c(m) = start[n] + m * delta[n],  m = 0 .. count[n] - 1   (the in-volume prefix of the ray)
// with (c0, c1, c2) = (row over H, column over W, bin over Z), read trilinearly with grid_sample's
// "border" padding (coordinates clamped to [0, size - 1]). Returns the first waypoint with the
// largest value and that value; a ray with count 0 gets index 0 and -inf. With window w > 0 it also
// returns the soft-argmax offset sum_k softmax(v_{i+k}) k over the in-volume waypoints i-w .. i+w,
// a sub-waypoint refinement of the depth (0 where w = 0).
// One pass per ray instead of a sparse [N*M, Z*H*W] product: the 8 taps of each waypoint are
// computed on the fly, nothing N x M-sized is read or written.
#include <torch/extension.h>
#include <ATen/Parallel.h>

#include <algorithm>
#include <cmath>
#include <limits>
#include <vector>

std::vector<torch::Tensor> ray_argmax(torch::Tensor logits, torch::Tensor start, torch::Tensor delta,
                                      torch::Tensor count, int64_t window) {
  TORCH_CHECK(logits.dim() == 4 && logits.scalar_type() == torch::kFloat && logits.is_contiguous(),
              "ray_argmax: logits must be a contiguous float32 [B, Z, H, W]");
  TORCH_CHECK(start.dim() == 2 && start.size(1) == 3 && start.scalar_type() == torch::kFloat && start.is_contiguous(),
              "ray_argmax: start must be a contiguous float32 [N, 3]");
  TORCH_CHECK(delta.sizes() == start.sizes() && delta.scalar_type() == torch::kFloat && delta.is_contiguous(),
              "ray_argmax: delta must be like start");
  TORCH_CHECK(count.dim() == 1 && count.size(0) == start.size(0) && count.scalar_type() == torch::kLong &&
                  count.is_contiguous(),
              "ray_argmax: count must be a contiguous int64 [N]");
  TORCH_CHECK(window >= 0, "ray_argmax: window must be >= 0");
  const int64_t B = logits.size(0), Z = logits.size(1), H = logits.size(2), W = logits.size(3), N = start.size(0);
  auto idx = torch::zeros({B, N}, logits.options().dtype(torch::kLong));
  auto best = torch::empty({B, N}, logits.options());
  auto offset = torch::zeros({B, N}, logits.options());
  const float *L = logits.data_ptr<float>(), *S0 = start.data_ptr<float>(), *DL = delta.data_ptr<float>();
  const int64_t* CN = count.data_ptr<int64_t>();
  int64_t* IO = idx.data_ptr<int64_t>();
  float *BO = best.data_ptr<float>(), *OO = offset.data_ptr<float>();
  const float hi[3] = {static_cast<float>(H - 1), static_cast<float>(W - 1), static_cast<float>(Z - 1)};
  at::parallel_for(0, B * N, 256, [&](int64_t lo, int64_t hi_) {
    std::vector<float> vals;  // the window's read-back buffer, grown to the longest ray this thread reads
    for (int64_t bn = lo; bn < hi_; ++bn) {
      const int64_t b = bn / N, n = bn % N;
      const float* vol = L + b * Z * H * W;
      auto value = [&](int64_t m) {  // trilinear read of waypoint m, "border" padding
        int64_t i0[3], i1[3];
        float f[3];
        for (int a = 0; a < 3; ++a) {
          const float c = std::min(std::max(S0[3 * n + a] + m * DL[3 * n + a], 0.f), hi[a]);
          const float fl = std::floor(c);
          i0[a] = static_cast<int64_t>(fl);
          i1[a] = std::min(i0[a] + 1, static_cast<int64_t>(hi[a]));
          f[a] = c - fl;
        }
        auto at = [&](int64_t r, int64_t col, int64_t z) { return vol[(z * H + r) * W + col]; };
        return (1 - f[2]) * ((1 - f[0]) * ((1 - f[1]) * at(i0[0], i0[1], i0[2]) + f[1] * at(i0[0], i1[1], i0[2])) +
                             f[0] * ((1 - f[1]) * at(i1[0], i0[1], i0[2]) + f[1] * at(i1[0], i1[1], i0[2]))) +
               f[2] * ((1 - f[0]) * ((1 - f[1]) * at(i0[0], i0[1], i1[2]) + f[1] * at(i0[0], i1[1], i1[2])) +
                       f[0] * ((1 - f[1]) * at(i1[0], i0[1], i1[2]) + f[1] * at(i1[0], i1[1], i1[2])));
      };
      // The values are kept (a ray has tens of waypoints) so that the window below reads them back
      // instead of recomputing five trilinear reads per ray (a quarter of the read-out's time).
      if (window > 0 && static_cast<int64_t>(vals.size()) < CN[n]) vals.resize(CN[n]);
      float bv = -std::numeric_limits<float>::infinity();
      int64_t bi = 0;
      for (int64_t m = 0; m < CN[n]; ++m) {
        const float v = value(m);
        if (window > 0) vals[m] = v;
        if (v > bv) {
          bv = v;
          bi = m;
        }
      }
      IO[bn] = bi;
      BO[bn] = bv;
      if (window > 0 && CN[n] > 0) {
        float num = 0.f, den = 0.f;
        for (int64_t k = std::max<int64_t>(0, bi - window); k <= std::min(CN[n] - 1, bi + window); ++k) {
          const float e = std::exp(vals[k] - bv);
          num += e * static_cast<float>(k - bi);
          den += e;
        }
        OO[bn] = num / den;
      }
    }
  });
  return {idx, best, offset};
}

// Vector helpers shared by the kernels: GCC / Clang vector values, kept in registers and loaded and
// stored with memcpy (which compiles to unaligned vector moves), in chunks of the widest vector
// register the CPU has. One 16-float value was one register with AVX-512, but with AVX2 only (the
// AMD EPYC of 2026-12-17) GCC split it through a stack slot and every FMA waited on a store, which
// made the decoder's deformable sampling 6x slower than its taps need (perf annotate: the hot loads
// and stores were on the stack). So: chunks of 8 floats (one ymm), or 16 (one zmm) with AVX-512.
#pragma once

#include <cstddef>
#include <cstdint>
#include <cstring>
#include <type_traits>

namespace simd {

typedef float f8 __attribute__((vector_size(8 * sizeof(float))));
typedef float f16 __attribute__((vector_size(16 * sizeof(float))));

// A row of DC floats as `count` vectors of `width` lanes; DC = 0: a width known at run time only,
// one float at a time (count 0: the caller loops over its run-time width).
template <int64_t DC>
struct Chunks {
#if defined(__AVX512F__)
  static constexpr int64_t width = DC == 0 ? 1 : DC % 16 == 0 ? 16 : 8;
#else
  static constexpr int64_t width = DC == 0 ? 1 : 8;
#endif
  static_assert(DC % (width) == 0, "Chunks: the row width must be a multiple of 8");
  static constexpr int64_t count = DC / width;
  using type = std::conditional_t<width == 16, f16, std::conditional_t<width == 8, f8, float>>;
};

template <typename T>
inline T load(const float* p) {
  T v;
  std::memcpy(&v, p, sizeof(T));
  return v;
}
template <typename T>
inline void store(float* p, const T& v) {
  std::memcpy(p, &v, sizeof(T));
}
inline float hsum(float v) { return v; }
template <typename T>
inline float hsum(const T& v) {
  float s = 0.f;
  for (size_t k = 0; k < sizeof(T) / sizeof(float); ++k) s += v[k];
  return s;
}

}  // namespace simd

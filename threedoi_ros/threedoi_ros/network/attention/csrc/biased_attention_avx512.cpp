// The package's attention kernel (biased_attention.h) with its two products on AVX-512-BF16 dot
// products (vdpbf16ps) instead of AMX tiles, for CPUs that have native bf16 dot products but no
// AMX. Same layouts, online softmax and bias as the AMX kernel; only the products differ. Built by
// setup.py into threedoi_ros/network/attention/csrc/_biased_attention_avx512*.so and loaded
// (threedoi_ros/network/attention/cpu_kernels.py) only where torch reports AVX-512 and
// `supported()` finds AVX512-BF16. Design notes: docs/design/amx-kernel.md.

#include "biased_attention.h"

#include <cpuid.h>
#include <immintrin.h>
#include <torch/library.h>

namespace {

using threedoi_kernel::BFloat16;
using threedoi_kernel::kLanes;
using threedoi_kernel::kQueries;

// C's rows [0, kRowsPerBlock) x vectors [0, V) (+)= A's rows times B, kept in V * kRowsPerBlock
// registers over the whole depth: per pair of depth, V loads of B, one broadcast of A's pair per
// row, V * rows dot products.
constexpr int kRowsPerBlock = 4;

template <int V>
inline void block_product(const BFloat16* a, int64_t lda, int64_t depth, const uint32_t* b, float* c, bool accumulate) {
  __m512 acc[kRowsPerBlock][V];
  for (int r = 0; r < kRowsPerBlock; ++r)
    for (int v = 0; v < V; ++v) acc[r][v] = accumulate ? _mm512_loadu_ps(c + r * kQueries + v * kLanes) : _mm512_setzero_ps();
  for (int64_t k2 = 0; k2 < depth / 2; ++k2) {
    __m512bh bv[V];
    for (int v = 0; v < V; ++v) bv[v] = (__m512bh)_mm512_loadu_si512(b + k2 * kQueries + v * kLanes);
    for (int r = 0; r < kRowsPerBlock; ++r) {
      const __m512bh av = (__m512bh)_mm512_set1_epi32(*reinterpret_cast<const int32_t*>(a + r * lda + 2 * k2));
      for (int v = 0; v < V; ++v) acc[r][v] = _mm512_dpbf16_ps(acc[r][v], av, bv[v]);
    }
  }
  for (int r = 0; r < kRowsPerBlock; ++r)
    for (int v = 0; v < V; ++v) _mm512_storeu_ps(c + r * kQueries + v * kLanes, acc[r][v]);
}

template <int V>
inline void rows_product(const BFloat16* a, int64_t lda, int64_t a_rows, int64_t depth, const uint32_t* b, float* c, bool accumulate) {
  for (int64_t row = 0; row < a_rows; row += kRowsPerBlock) block_product<V>(a + row * lda, lda, depth, b, c + row * kQueries, accumulate);
}

// The products on the vector units, for `threedoi_kernel::biased_attention`.
struct DotProducts {
  static constexpr int64_t kRows = kRowsPerBlock, kDepth = 2, kCols = kLanes;
  void product(const BFloat16* a, int64_t lda, int64_t a_rows, int64_t depth, const BFloat16* b, int64_t cols, float* c, bool accumulate) {
    const auto* pairs = reinterpret_cast<const uint32_t*>(b);
    switch (cols / kLanes) {
      case 1: return rows_product<1>(a, lda, a_rows, depth, pairs, c, accumulate);
      case 2: return rows_product<2>(a, lda, a_rows, depth, pairs, c, accumulate);
      case 3: return rows_product<3>(a, lda, a_rows, depth, pairs, c, accumulate);
      default: return rows_product<4>(a, lda, a_rows, depth, pairs, c, accumulate);
    }
  }
};

at::Tensor biased_attention(const at::Tensor& q, const at::Tensor& k, const at::Tensor& v, const at::Tensor& rel_h, const at::Tensor& rel_w,
                            double scale) {
  return threedoi_kernel::biased_attention<DotProducts>("threedoi_avx512::biased_attention", q, k, v, rel_h, rel_w, scale);
}

// Whether this CPU has AVX512-BF16 (CPUID leaf 7, sub-leaf 1, EAX bit 5) beside the AVX-512 F,
// BW, VL and DQ the file is compiled for (leaf 7, sub-leaf 0, EBX bits 16, 30, 31, 17).
bool supported() {
  unsigned eax = 0, ebx = 0, ecx = 0, edx = 0;
  if (!__get_cpuid_count(7, 0, &eax, &ebx, &ecx, &edx)) return false;
  const bool avx512 = (ebx >> 16 & 1) && (ebx >> 30 & 1) && (ebx >> 31 & 1) && (ebx >> 17 & 1);
  if (!__get_cpuid_count(7, 1, &eax, &ebx, &ecx, &edx)) return false;
  return avx512 && (eax >> 5 & 1);
}

}  // namespace

TORCH_LIBRARY(threedoi_avx512, m) {
  m.def("biased_attention(Tensor q, Tensor k, Tensor v, Tensor rel_h, Tensor rel_w, float scale) -> Tensor");
  m.def("supported() -> bool", supported);
}

TORCH_LIBRARY_IMPL(threedoi_avx512, CPU, m) { m.impl("biased_attention", biased_attention); }

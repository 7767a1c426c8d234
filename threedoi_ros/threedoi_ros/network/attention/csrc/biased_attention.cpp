// softmax(q k^T * scale + bias) v in bf16 on the CPU's matrix units (AMX), with SAM's decomposed
// relative-position bias, bias[i, j] = rel_h[i, row(j)] + rel_w[i, col(j)], added as the logits
// are made, for the fast path's global blocks and windows alike. torch's fused CPU kernel takes no
// such bias, so without this kernel the global blocks fold it into wider heads and zero-pad v
// (network/attention/folded.py) and the windows build it as a mask; this kernel does neither.
//
// The products run on the AMX tiles directly, not through oneDNN's small-matrix kernel, whose
// accumulator loads and stores dominated at these sizes (docs/performance-log.md). Built by
// setup.py into threedoi_ros/network/attention/csrc/_biased_attention*.so and loaded with
// torch.ops.load_library (threedoi_ros/network/attention/cpu_kernels.py) only on CPUs with AVX-512,
// since the whole file is compiled for AVX-512; `supported()` then checks AMX. The algorithm
// shared with the AVX-512-BF16 build is in biased_attention.h. Design notes:
// docs/design/amx-kernel.md.

#include "biased_attention.h"

#include <ATen/native/CPUBlas.h>
#include <cpuid.h>
#include <immintrin.h>
#include <sys/syscall.h>
#include <torch/library.h>
#include <unistd.h>

namespace {

using threedoi_kernel::BFloat16;
using threedoi_kernel::kQueries;
namespace cpublas = at::native::cpublas;

// All eight tiles are 16 rows of 64 bytes: 0-3 accumulate a 32 x 32 block of float32 (2 x 2
// tiles), 4-5 hold A (16 rows x 32 bf16 each), 6-7 hold B (16 bf16 pairs x 16 columns each).
void configure_tiles() {
  alignas(64) uint8_t config[64] = {};
  config[0] = 1;  // palette 1
  for (int tile = 0; tile < 8; ++tile) {
    config[16 + 2 * tile] = 64;  // bytes per row
    config[48 + tile] = 16;      // rows
  }
  _tile_loadconfig(config);
}

// The first `cols` columns of C (a_rows x 64 float32, row stride 64) = or += A (a_rows x depth
// bf16, row stride lda) times B, packed as depth/2 rows of 64 bf16 pairs (row stride 128 bf16),
// in 2 x 2 blocks of 16 x 16 tiles; a_rows, depth and cols are multiples of 32.
void tile_product(const BFloat16* a, int64_t lda, int64_t a_rows, int64_t depth, const BFloat16* b, int64_t cols, float* c, bool accumulate) {
  for (int64_t row = 0; row < a_rows; row += 32) {
    for (int64_t col = 0; col < cols; col += 32) {
      float* c0 = c + row * kQueries + col;
      if (accumulate) {
        _tile_loadd(0, c0, kQueries * 4);
        _tile_loadd(1, c0 + 16, kQueries * 4);
        _tile_loadd(2, c0 + 16 * kQueries, kQueries * 4);
        _tile_loadd(3, c0 + 16 * kQueries + 16, kQueries * 4);
      } else {
        _tile_zero(0);
        _tile_zero(1);
        _tile_zero(2);
        _tile_zero(3);
      }
      for (int64_t k = 0; k < depth; k += 32) {
        _tile_loadd(4, a + row * lda + k, lda * 2);
        _tile_loadd(5, a + (row + 16) * lda + k, lda * 2);
        _tile_loadd(6, b + k * kQueries + col * 2, kQueries * 4);
        _tile_loadd(7, b + k * kQueries + (col + 16) * 2, kQueries * 4);
        _tile_dpbf16ps(0, 4, 6);
        _tile_dpbf16ps(1, 4, 7);
        _tile_dpbf16ps(2, 5, 6);
        _tile_dpbf16ps(3, 5, 7);
      }
      _tile_stored(0, c0, kQueries * 4);
      _tile_stored(1, c0 + 16, kQueries * 4);
      _tile_stored(2, c0 + 16 * kQueries, kQueries * 4);
      _tile_stored(3, c0 + 16 * kQueries + 16, kQueries * 4);
    }
  }
}

// Linux grants a process the AMX tile state only on request (asked once per process).
bool tiles_granted() {
  static const bool granted = syscall(SYS_arch_prctl, 0x1023 /* ARCH_REQ_XCOMP_PERM */, 18 /* XFEATURE_XTILEDATA */) == 0;
  return granted;
}

// The products on the tiles, for `threedoi_kernel::biased_attention`: each worker thread loads
// the configuration when it starts its share and releases the tiles at the end.
struct Tiles {
  static constexpr int64_t kRows = 32, kDepth = 32, kCols = 32;
  Tiles() { configure_tiles(); }
  ~Tiles() {
    _tile_release();
    // torch's own brgemm caches which tile configuration is loaded: make it load its own again
    cpublas::brgemm_release();
  }
  void product(const BFloat16* a, int64_t lda, int64_t a_rows, int64_t depth, const BFloat16* b, int64_t cols, float* c, bool accumulate) {
    tile_product(a, lda, a_rows, depth, b, cols, c, accumulate);
  }
};

at::Tensor biased_attention(const at::Tensor& q, const at::Tensor& k, const at::Tensor& v, const at::Tensor& rel_h, const at::Tensor& rel_w,
                            double scale) {
  TORCH_CHECK(tiles_granted(), "threedoi::biased_attention: Linux refused this process the AMX tile state");
  return threedoi_kernel::biased_attention<Tiles>("threedoi::biased_attention", q, k, v, rel_h, rel_w, scale);
}

// Whether this CPU has AMX-BF16, AMX-TILE and AVX512-BF16 (CPUID leaf 7) and Linux grants the
// tile state, which the code above needs.
bool supported() {
  unsigned eax = 0, ebx = 0, ecx = 0, edx = 0;
  if (!__get_cpuid_count(7, 0, &eax, &ebx, &ecx, &edx)) return false;
  const bool amx = (edx >> 22 & 1) && (edx >> 24 & 1);
  if (!__get_cpuid_count(7, 1, &eax, &ebx, &ecx, &edx)) return false;
  return amx && (eax >> 5 & 1) && tiles_granted();
}

}  // namespace

TORCH_LIBRARY(threedoi, m) {
  m.def("biased_attention(Tensor q, Tensor k, Tensor v, Tensor rel_h, Tensor rel_w, float scale) -> Tensor");
  m.def("supported() -> bool", supported);
}

TORCH_LIBRARY_IMPL(threedoi, CPU, m) { m.impl("biased_attention", biased_attention); }

// softmax(q k^T * scale + bias) v in bf16 with SAM's decomposed relative-position bias,
// bias[i, j] = rel_h[i, row(j)] + rel_w[i, col(j)], added as the logits are made: the part of the
// package's attention kernels that does not depend on the matrix units. `biased_attention<Units>`
// takes the two products from `Units`, AMX tiles (biased_attention.cpp) or AVX-512-BF16 dot
// products (biased_attention_avx512.cpp); both read and write the same layouts. Design notes:
// docs/design/amx-kernel.md.
#pragma once

#include <ATen/ATen.h>
#include <ATen/Parallel.h>
#include <ATen/cpu/vec/vec.h>
#include <immintrin.h>

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <limits>
#include <utility>
#include <vector>

namespace threedoi_kernel {

using at::BFloat16;
using Vec = at::vec::Vectorized<float>;

// Queries per block and keys per step of the online softmax. The logits are kept keys x
// queries, so both products, S^T = K Q^T and O^T = V^T P^T, have the block's queries as the
// columns of their packed B. 128 keys per step halve the accumulator's loads and stores against
// 64; 256 overflows the L1 cache.
constexpr int64_t kQueries = 64;
constexpr int64_t kKeys = 128;
constexpr int64_t kLanes = 16;
constexpr int64_t kVectors = kQueries / kLanes;
static_assert(kKeys % kLanes == 0 && kQueries % 32 == 0, "steps and blocks of whole vectors and tiles");

constexpr int64_t ceil_to(int64_t n, int64_t multiple) { return (n + multiple - 1) / multiple * multiple; }

// The softmax runs in log2 units against a running reference per query, raised only when a
// step's sum of exp2(x - reference) exceeds 2^kSlack: the values then stay below about 2^64, far
// inside float32's and bf16's range (sums of 4096 such values included), and the accumulator is
// rescaled a few times per block instead of at every step. A step whose sum exceeds
// 2^kOverflow is exponentiated again.
constexpr float kSlack = 64.f;
constexpr float kOverflow = 100.f;
constexpr float kLog2e = 1.4426950408889634f;

// 2^t: a degree-3 polynomial of t's fraction (vreduceps: t - floor(t) in one operation; least
// squares in relative error, at most 7.7e-5, fifty times below bf16's rounding of the result)
// times 2^floor(t) (vscalefps floors its exponent itself). Five operations: the vector units are
// the kernel's bottleneck, so each one per logit counts.
inline __m512 exp2_fast(__m512 t) {
  const __m512 f = _mm512_reduce_ps(t, _MM_FROUND_TO_NEG_INF);
  __m512 p = _mm512_fmadd_ps(f, _mm512_set1_ps(0.077907167f), _mm512_set1_ps(0.226233199f));
  p = _mm512_fmadd_ps(f, p, _mm512_set1_ps(0.695777118f));
  p = _mm512_fmadd_ps(f, p, _mm512_set1_ps(0.999927819f));
  return _mm512_scalef_ps(p, t);
}

// Per (batch, head): the keys as a contiguous keys x D matrix (the A of S^T = K Q^T), then the
// values transposed in steps of kKeys keys, D x kKeys each (the A of O^T = V^T P^T), zero past
// the last key. The values are transposed 16 keys x 2 channels at a time, by a gather of the
// keys' channel pairs (a scalar transpose was a large share of the set-up), and only the tails
// past the last key are zeroed.
inline void lay_out_keys_and_values(const at::Tensor& k, const at::Tensor& v, int64_t heads, int64_t steps, BFloat16* out) {
  const int64_t keys = k.size(2), dim = k.size(3), per_head = steps * kKeys * dim * 2, padded = steps * kKeys;
  const BFloat16* kd = k.const_data_ptr<BFloat16>();
  const BFloat16* vd = v.const_data_ptr<BFloat16>();
  const int64_t v_stride = v.stride(2);
  alignas(64) int32_t lane_offsets[kLanes];
  for (int64_t lane = 0; lane < kLanes; ++lane) lane_offsets[lane] = static_cast<int32_t>(lane * v_stride * 2);
  const __m512i offsets = _mm512_load_si512(lane_offsets);
  at::parallel_for(0, k.size(0) * heads, 1, [&](int64_t begin, int64_t end) {
    for (int64_t bh = begin; bh < end; ++bh) {
      const BFloat16* kb = kd + (bh / heads) * k.stride(0) + (bh % heads) * k.stride(1);
      const BFloat16* vb = vd + (bh / heads) * v.stride(0) + (bh % heads) * v.stride(1);
      BFloat16* key_rows = out + bh * per_head;
      BFloat16* value_steps = key_rows + padded * dim;
      for (int64_t n = 0; n < keys; ++n) std::copy(kb + n * k.stride(2), kb + n * k.stride(2) + dim, key_rows + n * dim);
      std::fill(key_rows + keys * dim, key_rows + padded * dim, BFloat16(0.f));
      for (int64_t n = 0; n < padded; n += kLanes) {
        BFloat16* step = value_steps + (n / kKeys) * dim * kKeys + n % kKeys;
        if (n + kLanes <= keys) {
          for (int64_t d = 0; d < dim; d += 2) {
            const __m512i pairs = _mm512_i32gather_epi32(offsets, vb + n * v_stride + d, 1);
            _mm256_storeu_si256(reinterpret_cast<__m256i*>(step + d * kKeys), _mm512_cvtepi32_epi16(pairs));
            _mm256_storeu_si256(reinterpret_cast<__m256i*>(step + (d + 1) * kKeys), _mm512_cvtepi32_epi16(_mm512_srli_epi32(pairs, 16)));
          }
          continue;
        }
        for (int64_t d = 0; d < dim; ++d)
          for (int64_t i = 0; i < kLanes; ++i) step[d * kKeys + i] = n + i < keys ? vb[(n + i) * v_stride + d] : BFloat16(0.f);
      }
    }
  });
}

// One block's queries as the packed B of S^T = K Q^T (D/2 x queries x 2: bf16 pairs along D),
// and its bias terms queries-last in log2 units, by gathers of 16 queries; lanes past the last
// query repeat it and are never stored.
struct QueryBlock {
  const int64_t dim, key_rows, key_cols;
  std::vector<uint32_t> packed;
  std::vector<float> rel_h, rel_w;

  QueryBlock(int64_t dim, int64_t rows, int64_t cols)
      : dim(dim), key_rows(rows), key_cols(cols), packed(dim / 2 * kQueries), rel_h(rows * kQueries), rel_w(cols * kQueries) {}

  void gather(const BFloat16* q, int64_t q_stride, const BFloat16* h_terms, const at::Tensor& rel_h_t, const BFloat16* w_terms,
              const at::Tensor& rel_w_t, int64_t first, int64_t count, int64_t grid_cols) {
    for (int64_t t = 0; t < ceil_to(count, kLanes) / kLanes; ++t) {
      alignas(64) int32_t q_off[kLanes], h_off[kLanes], w_off[kLanes];
      for (int64_t lane = 0; lane < kLanes; ++lane) {
        const int64_t n = std::min(t * kLanes + lane, count - 1), m = first + n, row = m / grid_cols, col = m % grid_cols;
        q_off[lane] = static_cast<int32_t>(n * q_stride * 2);
        h_off[lane] = static_cast<int32_t>((row * rel_h_t.stride(2) + col * rel_h_t.stride(3)) * 2);
        w_off[lane] = static_cast<int32_t>((row * rel_w_t.stride(2) + col * rel_w_t.stride(3)) * 2);
      }
      const __m512i q_offsets = _mm512_load_si512(q_off);
      for (int64_t d2 = 0; d2 < dim / 2; ++d2)
        _mm512_storeu_si512(packed.data() + d2 * kQueries + t * kLanes, _mm512_i32gather_epi32(q_offsets, q + 2 * d2, 1));
      spread(_mm512_load_si512(h_off), h_terms, key_rows, rel_h.data() + t * kLanes);
      spread(_mm512_load_si512(w_off), w_terms, key_cols, rel_w.data() + t * kLanes);
    }
  }

  // bf16 pairs (i, i + 1) of 16 rows -> float32 rows i and i + 1 of 16 queries each
  static void spread(__m512i offsets, const BFloat16* base, int64_t count, float* out) {
    const __m512i high = _mm512_set1_epi32(static_cast<int32_t>(0xFFFF0000u));
    const __m512 log2e = _mm512_set1_ps(kLog2e);
    for (int64_t i = 0; i < count; i += 2) {
      const __m512i pair = _mm512_i32gather_epi32(offsets, base + i, 1);
      _mm512_storeu_ps(out + i * kQueries, _mm512_mul_ps(_mm512_castsi512_ps(_mm512_slli_epi32(pair, 16)), log2e));
      _mm512_storeu_ps(out + (i + 1) * kQueries, _mm512_mul_ps(_mm512_castsi512_ps(_mm512_and_si512(pair, high)), log2e));
    }
  }
};

inline void check_inputs(const char* name, const at::Tensor& q, const at::Tensor& k, const at::Tensor& v, const at::Tensor& rel_h,
                         const at::Tensor& rel_w) {
  for (const auto* t : {&q, &k, &v, &rel_h, &rel_w}) {
    TORCH_CHECK(t->device().is_cpu() && t->scalar_type() == at::kBFloat16, name, ": expected bf16 CPU tensors");
    TORCH_CHECK(t->stride(-1) == 1, name, ": the last axis of every input must be contiguous");
  }
  TORCH_CHECK(q.dim() == 4 && k.sizes() == v.sizes() && k.dim() == 4 && k.size(0) == q.size(0) && k.size(1) == q.size(1) &&
                  k.size(3) == q.size(3),
              name, ": q, k, v must be (batch, heads, tokens, dim) with one batch, head count and dim");
  TORCH_CHECK(rel_h.dim() == 5 && rel_w.dim() == 5 && rel_h.size(2) * rel_h.size(3) == q.size(2) &&
                  rel_w.sizes().slice(0, 4) == rel_h.sizes().slice(0, 4),
              name, ": rel_h, rel_w must be (batch, heads, rows, cols, keys per axis) over q's grid");
  const int64_t rows = rel_h.size(-1), cols = rel_w.size(-1);
  TORCH_CHECK(k.size(2) == rows * cols && rows % 2 == 0 && cols % 2 == 0 && q.size(3) % 32 == 0, name,
              ": needs keys = an even-sided grid of rel_h x rel_w positions and a head dim divisible by 32");
  // The gathers address a block's queries and bias terms by 32-bit byte offsets.
  const int64_t reach = std::max({kQueries * q.stride(2), rel_h.size(2) * rel_h.stride(2) + rel_h.size(3) * rel_h.stride(3),
                                  rel_w.size(2) * rel_w.stride(2) + rel_w.size(3) * rel_w.stride(3), kLanes * v.stride(2)});
  TORCH_CHECK(reach * 2 < std::numeric_limits<int32_t>::max(), name, ": inputs too large for 32-bit offsets");
}

// The attention with the products of `Units`, an object made once per worker thread (it may
// configure the matrix units, and release them when destroyed) that provides
//   product(a, lda, a_rows, depth, b, cols, c, accumulate): the first `cols` columns of C
//     (a_rows x kQueries float32, row stride kQueries) = or += A (a_rows x depth bf16, row
//     stride lda) times B packed as depth/2 rows of kQueries bf16 pairs; a_rows a multiple of
//     Units::kRows, depth a multiple of 32 for S^T (the head dim) and of Units::kDepth for O^T
//     (the step's keys), cols a multiple of Units::kCols;
// and the multiples kRows, kDepth, kCols.
template <typename Units>
at::Tensor biased_attention(const char* name, const at::Tensor& q, const at::Tensor& k, const at::Tensor& v, const at::Tensor& rel_h,
                            const at::Tensor& rel_w, double scale) {
  check_inputs(name, q, k, v, rel_h, rel_w);
  const int64_t batch = q.size(0), heads = q.size(1), length = q.size(2), dim = q.size(3), keys = k.size(2);
  const int64_t key_rows = rel_h.size(-1), key_cols = rel_w.size(-1), grid_cols = rel_h.size(3);
  const int64_t steps = (keys + kKeys - 1) / kKeys, per_head = steps * kKeys * dim * 2;
  auto laid_out = at::empty({batch * heads, per_head}, q.options());
  lay_out_keys_and_values(k, v, heads, steps, laid_out.data_ptr<BFloat16>());

  auto out = at::empty({batch, length, heads, dim}, q.options());
  const BFloat16* qd = q.const_data_ptr<BFloat16>();
  const BFloat16* rhd = rel_h.const_data_ptr<BFloat16>();
  const BFloat16* rwd = rel_w.const_data_ptr<BFloat16>();
  const BFloat16* kv = laid_out.const_data_ptr<BFloat16>();
  BFloat16* od = out.data_ptr<BFloat16>();
  const int64_t blocks = (length + kQueries - 1) / kQueries;
  // bf16 pairs (p[key, n], p[key + 1, n]) next to each other: the packed B of O^T = V^T P^T
  const __m512i interleave = _mm512_set_epi16(31, 15, 30, 14, 29, 13, 28, 12, 27, 11, 26, 10, 25, 9, 24, 8, 23, 7, 22, 6, 21, 5, 20, 4, 19,
                                              3, 18, 2, 17, 1, 16, 0);
  const Vec log2_scale(static_cast<float>(scale) * kLog2e), slack(std::exp2(kSlack)), tiny(std::exp2(-kSlack)), overflow(std::exp2(kOverflow)), zero(0.f);

  // Each key's row and column on the key grid (a division per key, once per call)
  std::vector<int32_t> key_row(keys), key_col(keys);
  for (int64_t key = 0; key < keys; ++key) {
    key_row[key] = static_cast<int32_t>(key / key_cols);
    key_col[key] = static_cast<int32_t>(key % key_cols);
  }

  at::parallel_for(0, batch * heads * blocks, 1, [&](int64_t begin, int64_t end) {
    Units units;
    // Denormals flushed in this thread (vscalefps makes them for logits 126 below the maximum,
    // and each costs a microcode assist); restored at the end.
    const unsigned int csr = _mm_getcsr();
    _mm_setcsr(csr | 0x8040);  // FTZ | DAZ
    QueryBlock block(dim, key_rows, key_cols);
    std::vector<float> logits(kKeys * kQueries), acc(dim * kQueries), shifted(key_rows * kLanes);
    std::vector<BFloat16> probs(kKeys * kQueries);
    for (int64_t z = begin; z < end; ++z) {
      const int64_t bh = z / blocks, b = bh / heads, h = bh % heads;
      const int64_t first = (z % blocks) * kQueries, count = std::min(kQueries, length - first);
      // A block cut short (a window's last 4 of 196 queries) computes fewer columns, not 64;
      // the columns past its queries hold stale but finite values and are never stored.
      const int64_t vectors = ceil_to(count, kLanes) / kLanes, cols = ceil_to(count, Units::kCols);
      block.gather(qd + b * q.stride(0) + h * q.stride(1) + first * q.stride(2), q.stride(2), rhd + b * rel_h.stride(0) + h * rel_h.stride(1),
                   rel_h, rwd + b * rel_w.stride(0) + h * rel_w.stride(1), rel_w, first, count, grid_cols);
      const BFloat16* key_block = kv + bh * per_head;
      const BFloat16* value_steps = key_block + steps * kKeys * dim;
      const BFloat16* packed_q = reinterpret_cast<const BFloat16*>(block.packed.data());
      Vec ref[kVectors], sum[kVectors];
      for (int64_t t = 0; t < kVectors; ++t) ref[t] = sum[t] = zero;
      for (int64_t step = 0; step < steps; ++step) {
        const int64_t first_key = step * kKeys, step_keys = std::min(kKeys, keys - first_key);
        units.product(key_block + first_key * dim, dim, ceil_to(step_keys, Units::kRows), dim, packed_q, cols, logits.data(), false);
        // The biased logits in log2 units, less the reference, of keys j and j + 1 for queries
        // o to o + 15 (one column t of queries at a time, so that sums and maxima stay in
        // registers), after `shift` has subtracted the reference from the step's rows of h terms
        // once rather than from every logit.
        const float* w_terms = block.rel_w.data();
        auto shift = [&](int64_t t) {
          for (int64_t r = key_row[first_key]; r <= key_row[first_key + step_keys - 1]; ++r)
            (Vec::loadu(block.rel_h.data() + r * kQueries + t * kLanes) - ref[t]).store(shifted.data() + r * kLanes);
        };
        auto logits_of = [&](int64_t j, int64_t o) {
          const int64_t key = first_key + j;
          const float* s = logits.data() + j * kQueries + o;
          const Vec h0 = Vec::loadu(shifted.data() + key_row[key] * kLanes), h1 = Vec::loadu(shifted.data() + key_row[key + 1] * kLanes);
          const Vec y0 = at::vec::fmadd(Vec::loadu(s), log2_scale, h0 + Vec::loadu(w_terms + key_col[key] * kQueries + o));
          const Vec y1 = at::vec::fmadd(Vec::loadu(s + kQueries), log2_scale, h1 + Vec::loadu(w_terms + key_col[key + 1] * kQueries + o));
          return std::make_pair(y0, y1);
        };
        // The step's maximum over the reference, for a probe.
        auto maximum = [&](int64_t t) {
          shift(t);
          Vec top(-std::numeric_limits<float>::infinity());
          for (int64_t j = 0; j < step_keys; j += 2) {
            const auto [y0, y1] = logits_of(j, t * kLanes);
            top = at::vec::maximum(top, at::vec::maximum(y0, y1));
          }
          return top;
        };
        // The step's exponentials into the packed P^T, added to the sums; returns the step's sums.
        // No maximum is tracked: a step's sum bounds it well enough (see below), and one
        // operation fewer per logit is 8% of the kernel.
        auto exponentiate = [&](int64_t t) {
          shift(t);
          const int64_t o = t * kLanes;
          Vec total0 = zero, total1 = zero;
          for (int64_t j = 0; j < step_keys; j += 2) {
            const auto [y0, y1] = logits_of(j, o);
            const Vec e0 = exp2_fast(y0), e1 = exp2_fast(y1);
            total0 += e0;
            total1 += e1;
            const __m512i pair = (__m512i)_mm512_cvtne2ps_pbh(e1, e0);
            _mm512_storeu_si512(probs.data() + j * kQueries + 2 * o, _mm512_permutexvar_epi16(interleave, pair));
          }
          const Vec total = total0 + total1;
          sum[t] = sum[t] + total;
          return total;
        };
        // The sums and the accumulator's columns t, times alpha: a new reference for them.
        auto rescale = [&](int64_t t, const Vec& alpha) {
          sum[t] = sum[t] * alpha;
          for (int64_t d = 0; d < dim; ++d) {
            float* a = acc.data() + d * kQueries + t * kLanes;
            (Vec::loadu(a) * alpha).store(a);
          }
        };
        // The reference starts at 0. A step whose sum exceeds 2^kSlack raises it by
        // floor(log2(sum)), which lies between the step's maximum and 7 above it, after the
        // step's product. A step past 2^kOverflow (or NaN), or a first step below 2^-kSlack (the
        // logits far below 0), is probed for its maximum, moved to it and exponentiated again.
        Vec raised[kVectors];
        for (int64_t t = 0; t < vectors; ++t) {
          const Vec before = sum[t], total = exponentiate(t);
          raised[t] = ref[t];
          const __mmask16 low = step == 0 ? _mm512_cmp_ps_mask(total, tiny, _CMP_LT_OQ) : 0;
          const __mmask16 raise = _mm512_cmp_ps_mask(total, slack, _CMP_NLE_UQ);
          if (!raise && !low) continue;
          raised[t] = _mm512_mask_add_ps(ref[t], raise, ref[t], _mm512_getexp_ps(total));
          if (!low && !_mm512_cmp_ps_mask(total, overflow, _CMP_NLE_UQ)) continue;  // raised after the product
          const Vec top = ref[t] + maximum(t);
          raised[t] = step == 0 ? top : at::vec::maximum(ref[t], top);
          sum[t] = before;
          if (step > 0) rescale(t, exp2_fast(ref[t] - raised[t]));
          ref[t] = raised[t];
          exponentiate(t);
        }
        // Past the last key the values are zeros, so the last step's stale rows of P^T add 0
        // (the buffers start as zeros, and every value they take later is finite).
        units.product(value_steps + step * dim * kKeys, kKeys, dim, ceil_to(step_keys, Units::kDepth), probs.data(), cols, acc.data(), step > 0);
        for (int64_t t = 0; t < vectors; ++t) {
          if (!_mm512_cmp_ps_mask(raised[t], ref[t], _CMP_NEQ_OQ)) continue;
          rescale(t, exp2_fast(ref[t] - raised[t]));
          ref[t] = raised[t];
        }
      }
      alignas(64) float inverse[kQueries];
      for (int64_t t = 0; t < vectors; ++t) (Vec(1.f) / sum[t]).store(inverse + t * kLanes);
      for (int64_t n = 0; n < count; ++n) {
        BFloat16* o = od + ((b * length + first + n) * heads + h) * dim;
        for (int64_t d = 0; d < dim; ++d) o[d] = static_cast<BFloat16>(acc[d * kQueries + n] * inverse[n]);
      }
    }
    _mm_setcsr(csr);
  });
  return out.transpose(1, 2);
}

}  // namespace threedoi_kernel

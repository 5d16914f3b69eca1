// The polar-grid bilinear image gather of `darswin_jax.sampling.sample_polar` as an XLA:CPU FFI kernel.
//
// out[b, i, k, c] = bilinear(image[b], row, col)[c] with
//   row = centre + (radii[b, i] * cos[k]) * scale,   col = centre + (radii[b, i] * sin[k]) * scale,
// align-corners pixel centres at integers and zero outside the image: the arithmetic of
// `gather.bilinear_rc(image, grid_to_pixels(r cos), grid_to_pixels(r sin))`, step by step (clamp to [-1, size],
// floor, validity-masked per-axis weights, clipped tap indices), so the two agree to float rounding.
//
// Why a kernel: XLA:CPU vectorises the gather loop over 8 samples but fetches each of the 4 taps x C values with a
// scalar load and a vector insert; the loop is bound by that shuffle port (~14 cycles a sample, ~2.3 ms for 8
// images x 102,400 samples x 3 channels on the 2-core CI machine). Here the index and weight arithmetic runs on
// 16 (AVX-512) or 8 (AVX2) samples at once and the taps come from hardware gathers: per tap, one per channel
// (AVX2), or one 64-bit gather per pair of channels and one 32-bit gather for an odd last channel (AVX-512).
//
// Shapes: image (..., H, W, C) and radii (..., R) with the same leading (batch) dimensions; out (..., R, A, C).
// Attributes: cos, sin (A floats each), centre, scale. Rows (b, i) are split into chunks run on XLA's intra-op
// thread pool; the calling thread takes chunks too, so it never waits on a pool that has no free thread.
//
// Built at first use by darswin_jax/native.py with the host's compiler (-O3 -march=native).

#include <algorithm>
#include <atomic>
#include <cmath>
#include <cstdint>
#include <limits>
#include <memory>
#include <thread>

#if defined(__AVX512F__) || defined(__AVX2__)
#include <immintrin.h>
#endif

#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace {

struct Problem {
  const float* image;   // (batch, H, W, C)
  const float* radii;   // (batch, R)
  const float* cosv;    // (A)
  const float* sinv;    // (A)
  float* out;           // (batch, R, A, C)
  int64_t H, W, C, R, A;
  float centre, scale;
};

// Scalar reference of one sample: also the tail of the vector paths for C other than 1 and 3.
inline void sample_scalar(const Problem& p, const float* im, float r, int64_t k, float* dst) {
  const float H = static_cast<float>(p.H), W = static_cast<float>(p.W);
  float row = std::fma(r * p.cosv[k], p.scale, p.centre);
  float col = std::fma(r * p.sinv[k], p.scale, p.centre);
  if (std::isnan(row) || std::isnan(col)) {  // a NaN radius: NaN out, as the XLA path gives
    for (int64_t c = 0; c < p.C; ++c) dst[c] = std::numeric_limits<float>::quiet_NaN();
    return;
  }
  row = std::min(std::max(row, -1.0f), H);
  col = std::min(std::max(col, -1.0f), W);
  const float rf = std::floor(row), cf = std::floor(col);
  const float fr = row - rf, fc = col - cf;
  const int64_t ri = static_cast<int64_t>(rf), ci = static_cast<int64_t>(cf);
  const float wr0 = (ri >= 0 && ri <= p.H - 1) ? 1.0f - fr : 0.0f;
  const float wr1 = (ri + 1 <= p.H - 1) ? fr : 0.0f;
  const float wc0 = (ci >= 0 && ci <= p.W - 1) ? 1.0f - fc : 0.0f;
  const float wc1 = (ci + 1 <= p.W - 1) ? fc : 0.0f;
  const int64_t b0 = std::clamp<int64_t>(ri, 0, p.H - 1) * p.W, b1 = std::clamp<int64_t>(ri + 1, 0, p.H - 1) * p.W;
  const int64_t c0 = std::clamp<int64_t>(ci, 0, p.W - 1), c1 = std::clamp<int64_t>(ci + 1, 0, p.W - 1);
  const float* t00 = im + (b0 + c0) * p.C;
  const float* t01 = im + (b0 + c1) * p.C;
  const float* t10 = im + (b1 + c0) * p.C;
  const float* t11 = im + (b1 + c1) * p.C;
  const float w00 = wr0 * wc0, w01 = wr0 * wc1, w10 = wr1 * wc0, w11 = wr1 * wc1;
  for (int64_t c = 0; c < p.C; ++c) {
    float acc = t00[c] * w00;
    acc = std::fma(t01[c], w01, acc);
    acc = std::fma(t10[c], w10, acc);
    acc = std::fma(t11[c], w11, acc);
    dst[c] = acc;
  }
}

#if defined(__AVX512F__)
constexpr int kLanes = 16;
constexpr const char* kIsa = "avx512";

// Permutations that interleave 16 RGB samples, given as lo / hi (channels 0, 1 of samples 0-7 / 8-15, pairwise)
// and ch2 (channel 2 of samples 0-15), into the 48 output floats v0 | v1 | v2 (element e: sample e / 3, channel
// e % 3). v0 draws on (lo, ch2), v2 on (hi, ch2), v1 on (lo, hi) and then ch2 where take_ch2 is set.
struct Rgb {
  alignas(64) int32_t first[3][16];
  alignas(64) int32_t ch2_of_middle[16];
  __mmask16 take_ch2 = 0;
};

const Rgb& rgb_tables() {
  static const Rgb tables = [] {
    Rgb m{};
    for (int q = 0; q < 3; ++q) {
      for (int k = 0; k < 16; ++k) {
        const int e = 16 * q + k, s = e / 3, c = e % 3;
        // A two-source permute indexes its first source by 0-15 and its second by 16-31.
        const int pair_lane = 2 * (s % 8) + c;  // lane of (s, c < 2) in lo (s < 8) or hi (s >= 8)
        if (q != 1) {
          m.first[q][k] = c < 2 ? pair_lane : 16 + s;
        } else {
          m.first[q][k] = c < 2 ? (s < 8 ? pair_lane : 16 + pair_lane) : 0;
          m.ch2_of_middle[k] = s;
          if (c == 2) m.take_ch2 = static_cast<__mmask16>(m.take_ch2 | (1u << k));
        }
      }
    }
    return m;
  }();
  return tables;
}

// 16 samples of one ring: k0..k0+15 (all inside [0, A)).
inline void block(const Problem& p, const float* im, float r, int64_t k0, float* dst) {
  const __m512 vr = _mm512_set1_ps(r);
  const __m512 row_raw = _mm512_fmadd_ps(_mm512_mul_ps(vr, _mm512_loadu_ps(p.cosv + k0)), _mm512_set1_ps(p.scale),
                                         _mm512_set1_ps(p.centre));
  const __m512 col_raw = _mm512_fmadd_ps(_mm512_mul_ps(vr, _mm512_loadu_ps(p.sinv + k0)), _mm512_set1_ps(p.scale),
                                         _mm512_set1_ps(p.centre));
  // max(lo, x) and min(hi, x) return x when x is NaN (the second operand): a NaN radius gives NaN weights.
  const __m512 lo = _mm512_set1_ps(-1.0f), one = _mm512_set1_ps(1.0f);
  const __m512 row = _mm512_min_ps(_mm512_set1_ps(static_cast<float>(p.H)), _mm512_max_ps(lo, row_raw));
  const __m512 col = _mm512_min_ps(_mm512_set1_ps(static_cast<float>(p.W)), _mm512_max_ps(lo, col_raw));
  const __m512 rf = _mm512_floor_ps(row), cf = _mm512_floor_ps(col);
  const __m512 fr = _mm512_sub_ps(row, rf), fc = _mm512_sub_ps(col, cf);
  const __m512i zero = _mm512_setzero_si512(), ones = _mm512_set1_epi32(1);
  const __m512i hmax = _mm512_set1_epi32(static_cast<int>(p.H - 1)), wmax = _mm512_set1_epi32(static_cast<int>(p.W - 1));
  const __m512i ri = _mm512_cvttps_epi32(rf), ci = _mm512_cvttps_epi32(cf);
  const __m512i ri1 = _mm512_add_epi32(ri, ones), ci1 = _mm512_add_epi32(ci, ones);
  const __mmask16 ok_r0 = _mm512_cmpge_epi32_mask(ri, zero) & _mm512_cmple_epi32_mask(ri, hmax);
  const __mmask16 ok_r1 = _mm512_cmple_epi32_mask(ri1, hmax);
  const __mmask16 ok_c0 = _mm512_cmpge_epi32_mask(ci, zero) & _mm512_cmple_epi32_mask(ci, wmax);
  const __mmask16 ok_c1 = _mm512_cmple_epi32_mask(ci1, wmax);
  const __m512 wr0 = _mm512_maskz_sub_ps(ok_r0, one, fr), wr1 = _mm512_maskz_mov_ps(ok_r1, fr);
  const __m512 wc0 = _mm512_maskz_sub_ps(ok_c0, one, fc), wc1 = _mm512_maskz_mov_ps(ok_c1, fc);
  const __m512i row_stride = _mm512_set1_epi32(static_cast<int>(p.W * p.C)), vc = _mm512_set1_epi32(static_cast<int>(p.C));
  const __m512i b0 = _mm512_mullo_epi32(_mm512_min_epi32(_mm512_max_epi32(ri, zero), hmax), row_stride);
  const __m512i b1 = _mm512_mullo_epi32(_mm512_min_epi32(_mm512_max_epi32(ri1, zero), hmax), row_stride);
  const __m512i c0 = _mm512_mullo_epi32(_mm512_min_epi32(_mm512_max_epi32(ci, zero), wmax), vc);
  const __m512i c1 = _mm512_mullo_epi32(_mm512_min_epi32(_mm512_max_epi32(ci1, zero), wmax), vc);
  const __m512i i00 = _mm512_add_epi32(b0, c0), i01 = _mm512_add_epi32(b0, c1);
  const __m512i i10 = _mm512_add_epi32(b1, c0), i11 = _mm512_add_epi32(b1, c1);
  const __m512 w00 = _mm512_mul_ps(wr0, wc0), w01 = _mm512_mul_ps(wr0, wc1);
  const __m512 w10 = _mm512_mul_ps(wr1, wc0), w11 = _mm512_mul_ps(wr1, wc1);
  // One channel of 16 samples: a 32-bit gather per tap.
  auto channel = [&](int64_t c) {
    const float* base = im + c;
    __m512 acc = _mm512_mul_ps(_mm512_i32gather_ps(i00, base, 4), w00);
    acc = _mm512_fmadd_ps(_mm512_i32gather_ps(i01, base, 4), w01, acc);
    acc = _mm512_fmadd_ps(_mm512_i32gather_ps(i10, base, 4), w10, acc);
    return _mm512_fmadd_ps(_mm512_i32gather_ps(i11, base, 4), w11, acc);
  };
  // Channels c, c + 1 of 16 samples: a 64-bit gather fetches both of a tap at once (a gather's cost is per lane,
  // so this is ~1/3 cheaper than two 32-bit ones). lo = (s0c, s0c+1, ..., s7c+1), hi = samples 8-15.
  auto channel_pair = [&](int64_t c, __m512& lo, __m512& hi) {
    const double* base = reinterpret_cast<const double*>(im + c);
    const __m512i dup_lo = _mm512_set_epi32(7, 7, 6, 6, 5, 5, 4, 4, 3, 3, 2, 2, 1, 1, 0, 0);
    const __m512i dup_hi = _mm512_set_epi32(15, 15, 14, 14, 13, 13, 12, 12, 11, 11, 10, 10, 9, 9, 8, 8);
    const __m512i idx[4] = {i00, i01, i10, i11};
    const __m512 w[4] = {w00, w01, w10, w11};
    lo = _mm512_setzero_ps();
    hi = _mm512_setzero_ps();
    for (int t = 0; t < 4; ++t) {
      const __m512 glo = _mm512_castpd_ps(_mm512_i32gather_pd(_mm512_castsi512_si256(idx[t]), base, 4));
      const __m512 ghi = _mm512_castpd_ps(_mm512_i32gather_pd(_mm512_extracti64x4_epi64(idx[t], 1), base, 4));
      lo = _mm512_fmadd_ps(glo, _mm512_permutexvar_ps(dup_lo, w[t]), lo);
      hi = _mm512_fmadd_ps(ghi, _mm512_permutexvar_ps(dup_hi, w[t]), hi);
    }
  };
  if (p.C == 1) {
    _mm512_storeu_ps(dst, channel(0));
  } else if (p.C == 3) {
    __m512 lo, hi;
    channel_pair(0, lo, hi);
    const __m512 ch2 = channel(2);
    const Rgb& m = rgb_tables();
    const __m512 v0 = _mm512_permutex2var_ps(lo, _mm512_load_si512(m.first[0]), ch2);
    __m512 v1 = _mm512_permutex2var_ps(lo, _mm512_load_si512(m.first[1]), hi);
    v1 = _mm512_mask_permutexvar_ps(v1, m.take_ch2, _mm512_load_si512(m.ch2_of_middle), ch2);
    const __m512 v2 = _mm512_permutex2var_ps(hi, _mm512_load_si512(m.first[2]), ch2);
    _mm512_storeu_ps(dst, v0);
    _mm512_storeu_ps(dst + 16, v1);
    _mm512_storeu_ps(dst + 32, v2);
  } else {
    alignas(64) float tmp[2 * kLanes];
    int64_t c = 0;
    for (; c + 1 < p.C; c += 2) {
      __m512 lo, hi;
      channel_pair(c, lo, hi);
      _mm512_store_ps(tmp, lo);
      _mm512_store_ps(tmp + kLanes, hi);
      for (int t = 0; t < kLanes; ++t) {
        dst[t * p.C + c] = tmp[2 * t];
        dst[t * p.C + c + 1] = tmp[2 * t + 1];
      }
    }
    if (c < p.C) {
      _mm512_store_ps(tmp, channel(c));
      for (int t = 0; t < kLanes; ++t) dst[t * p.C + c] = tmp[t];
    }
  }
}
#elif defined(__AVX2__)
constexpr int kLanes = 8;
constexpr const char* kIsa = "avx2";

inline __m256 keep(__m256i mask, __m256 x) { return _mm256_and_ps(_mm256_castsi256_ps(mask), x); }

// 8 samples of one ring: k0..k0+7 (all inside [0, A)).
inline void block(const Problem& p, const float* im, float r, int64_t k0, float* dst) {
  const __m256 vr = _mm256_set1_ps(r);
  const __m256 row_raw = _mm256_fmadd_ps(_mm256_mul_ps(vr, _mm256_loadu_ps(p.cosv + k0)), _mm256_set1_ps(p.scale),
                                         _mm256_set1_ps(p.centre));
  const __m256 col_raw = _mm256_fmadd_ps(_mm256_mul_ps(vr, _mm256_loadu_ps(p.sinv + k0)), _mm256_set1_ps(p.scale),
                                         _mm256_set1_ps(p.centre));
  const __m256 lo = _mm256_set1_ps(-1.0f), one = _mm256_set1_ps(1.0f);
  const __m256 row = _mm256_min_ps(_mm256_set1_ps(static_cast<float>(p.H)), _mm256_max_ps(lo, row_raw));
  const __m256 col = _mm256_min_ps(_mm256_set1_ps(static_cast<float>(p.W)), _mm256_max_ps(lo, col_raw));
  const __m256 rf = _mm256_floor_ps(row), cf = _mm256_floor_ps(col);
  const __m256 fr = _mm256_sub_ps(row, rf), fc = _mm256_sub_ps(col, cf);
  const __m256i zero = _mm256_setzero_si256(), ones = _mm256_set1_epi32(1), minus1 = _mm256_set1_epi32(-1);
  const __m256i hmax = _mm256_set1_epi32(static_cast<int>(p.H - 1)), wmax = _mm256_set1_epi32(static_cast<int>(p.W - 1));
  const __m256i ri = _mm256_cvttps_epi32(rf), ci = _mm256_cvttps_epi32(cf);
  const __m256i ri1 = _mm256_add_epi32(ri, ones), ci1 = _mm256_add_epi32(ci, ones);
  // ri lies in [-1, H] after the clamp: valid means ri > -1 and ri < H (likewise for columns).
  const __m256i ok_r0 = _mm256_and_si256(_mm256_cmpgt_epi32(ri, minus1), _mm256_cmpgt_epi32(_mm256_add_epi32(hmax, ones), ri));
  const __m256i ok_r1 = _mm256_cmpgt_epi32(_mm256_add_epi32(hmax, ones), ri1);
  const __m256i ok_c0 = _mm256_and_si256(_mm256_cmpgt_epi32(ci, minus1), _mm256_cmpgt_epi32(_mm256_add_epi32(wmax, ones), ci));
  const __m256i ok_c1 = _mm256_cmpgt_epi32(_mm256_add_epi32(wmax, ones), ci1);
  const __m256 wr0 = keep(ok_r0, _mm256_sub_ps(one, fr)), wr1 = keep(ok_r1, fr);
  const __m256 wc0 = keep(ok_c0, _mm256_sub_ps(one, fc)), wc1 = keep(ok_c1, fc);
  const __m256i row_stride = _mm256_set1_epi32(static_cast<int>(p.W * p.C)), vc = _mm256_set1_epi32(static_cast<int>(p.C));
  const __m256i b0 = _mm256_mullo_epi32(_mm256_min_epi32(_mm256_max_epi32(ri, zero), hmax), row_stride);
  const __m256i b1 = _mm256_mullo_epi32(_mm256_min_epi32(_mm256_max_epi32(ri1, zero), hmax), row_stride);
  const __m256i c0 = _mm256_mullo_epi32(_mm256_min_epi32(_mm256_max_epi32(ci, zero), wmax), vc);
  const __m256i c1 = _mm256_mullo_epi32(_mm256_min_epi32(_mm256_max_epi32(ci1, zero), wmax), vc);
  const __m256i i00 = _mm256_add_epi32(b0, c0), i01 = _mm256_add_epi32(b0, c1);
  const __m256i i10 = _mm256_add_epi32(b1, c0), i11 = _mm256_add_epi32(b1, c1);
  const __m256 w00 = _mm256_mul_ps(wr0, wc0), w01 = _mm256_mul_ps(wr0, wc1);
  const __m256 w10 = _mm256_mul_ps(wr1, wc0), w11 = _mm256_mul_ps(wr1, wc1);
  alignas(32) float tmp[kLanes];
  for (int64_t c = 0; c < p.C; ++c) {
    const float* base = im + c;
    __m256 acc = _mm256_mul_ps(_mm256_i32gather_ps(base, i00, 4), w00);
    acc = _mm256_fmadd_ps(_mm256_i32gather_ps(base, i01, 4), w01, acc);
    acc = _mm256_fmadd_ps(_mm256_i32gather_ps(base, i10, 4), w10, acc);
    acc = _mm256_fmadd_ps(_mm256_i32gather_ps(base, i11, 4), w11, acc);
    if (p.C == 1) {
      _mm256_storeu_ps(dst, acc);
    } else {
      _mm256_store_ps(tmp, acc);
      for (int t = 0; t < kLanes; ++t) dst[t * p.C + c] = tmp[t];
    }
  }
}
#else
constexpr int kLanes = 1;
constexpr const char* kIsa = "scalar";

inline void block(const Problem& p, const float* im, float r, int64_t k0, float* dst) {
  sample_scalar(p, im, r, k0, dst);
}
#endif

// Rows [row_begin, row_end) of the flattened (batch x R) ring list.
void run_rows(const Problem& p, int64_t row_begin, int64_t row_end) {
  const int64_t plane = p.H * p.W * p.C;
  for (int64_t row = row_begin; row < row_end; ++row) {
    const float* im = p.image + (row / p.R) * plane;
    const float r = p.radii[row];
    float* dst = p.out + row * p.A * p.C;
    int64_t k = 0;
    for (; k + kLanes <= p.A; k += kLanes) block(p, im, r, k, dst + k * p.C);
    for (; k < p.A; ++k) sample_scalar(p, im, r, k, dst + k * p.C);
  }
}

struct Shared {
  Problem problem;
  int64_t rows = 0, chunk = 0, chunks = 0;
  std::atomic<int64_t> next{0}, done{0};

  void work() {
    for (int64_t c; (c = next.fetch_add(1, std::memory_order_relaxed)) < chunks;) {
      run_rows(problem, c * chunk, std::min(rows, (c + 1) * chunk));
      done.fetch_add(1, std::memory_order_release);
    }
  }
};

// Images smaller than this many output values are not worth a second thread.
constexpr int64_t kValuesPerTask = 1 << 16;

ffi::Error PolarBilinear(ffi::ThreadPool pool, ffi::Buffer<ffi::F32> image, ffi::Buffer<ffi::F32> radii,
                         ffi::Span<const float> cosv, ffi::Span<const float> sinv, float centre, float scale,
                         ffi::ResultBuffer<ffi::F32> out) {
  const auto idims = image.dimensions(), rdims = radii.dimensions(), odims = out->dimensions();
  if (idims.size() < 3 || rdims.size() != idims.size() - 2 || odims.size() != idims.size()) {
    return ffi::Error::InvalidArgument("darswin_polar_bilinear: expected image (..., H, W, C), radii (..., R)");
  }
  const size_t lead = idims.size() - 3;
  int64_t batch = 1;
  for (size_t d = 0; d < lead; ++d) {
    if (rdims[d] != idims[d] || odims[d] != idims[d]) {
      return ffi::Error::InvalidArgument("darswin_polar_bilinear: image and radii batch dimensions differ");
    }
    batch *= idims[d];
  }
  Problem p{image.typed_data(), radii.typed_data(), cosv.begin(), sinv.begin(), out->typed_data(),
            idims[lead], idims[lead + 1], idims[lead + 2], rdims[lead], static_cast<int64_t>(cosv.size()),
            centre, scale};
  if (sinv.size() != cosv.size() || odims[lead] != p.R || odims[lead + 1] != p.A || odims[lead + 2] != p.C) {
    return ffi::Error::InvalidArgument("darswin_polar_bilinear: output shape does not match (..., R, A, C)");
  }
  // The kernel's int32 tap offsets must not overflow.
  if (p.H * p.W * p.C >= (int64_t{1} << 31)) {
    return ffi::Error::InvalidArgument("darswin_polar_bilinear: image too large for int32 offsets");
  }
  const int64_t rows = batch * p.R;
  if (rows == 0 || p.A == 0 || p.C == 0) return ffi::Error::Success();

  auto shared = std::make_shared<Shared>();
  shared->problem = p;
  shared->rows = rows;
  const int64_t threads = std::max<int64_t>(1, pool.num_threads());
  const int64_t tasks = std::clamp<int64_t>(rows * p.A * p.C / kValuesPerTask, 1, threads);
  // A few chunks per thread balance a pool whose threads are busy elsewhere.
  shared->chunk = std::max<int64_t>(1, rows / (4 * tasks));
  shared->chunks = (rows + shared->chunk - 1) / shared->chunk;
  for (int64_t t = 1; t < tasks; ++t) pool.Schedule([shared] { shared->work(); });
  shared->work();
  while (shared->done.load(std::memory_order_acquire) < shared->chunks) std::this_thread::yield();
  return ffi::Error::Success();
}

}  // namespace

XLA_FFI_DEFINE_HANDLER_SYMBOL(DarswinPolarBilinear, PolarBilinear,
                              ffi::Ffi::Bind()
                                  .Ctx<ffi::ThreadPool>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Attr<ffi::Span<const float>>("cos")
                                  .Attr<ffi::Span<const float>>("sin")
                                  .Attr<float>("centre")
                                  .Attr<float>("scale")
                                  .Ret<ffi::Buffer<ffi::F32>>());

extern "C" const char* darswin_native_isa() { return kIsa; }

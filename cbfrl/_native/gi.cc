// The batched dual active-set projection of cbfrl.projection, per problem in C++.
//
//   u* = argmin_u ½‖u − u0‖²  s.t.  a_j·u ≤ b_j (j < m),  lo ≤ u ≤ hi           (6), (43)
//
// The same Goldfarb-Idnani method as cbfrl._active_set._gi_solve, step for step: the same start
// (u0, no active row), the same choice of row (the most violated, first on ties), the same
// tolerances, the same rank-1 updates of the inverse Gram matrix and the same final refinement,
// so both paths return the same point up to rounding. Written per problem (Solve), or for a few
// problems side by side in the lanes of one vector with the same arithmetic (SolveLanes),
// everything lives in registers and L1; XLA's batched form streams the whole batch's state
// through memory at every step, which made it memory-bound on CPU (docs/measurements.md).
//
// An XLA FFI handler: the batch is cut into chunks that the caller and XLA's intra-op thread pool solve
// (SolveBatch); and two host entries through ctypes, a batch (CbfrlProjectBatch) and one problem
// (CbfrlProjectOne).
#include <algorithm>
#include <chrono>
#include <atomic>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <limits>
#include <memory>
#include <thread>
#include <type_traits>
#include <utility>
#include <vector>

#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

#include "gi_solve.h"

namespace {

// The batch is cut into chunks that the caller and helper threads claim from a shared counter. The
// caller never waits for a helper's solve: a helper solves its chunk from its own copy of the
// inputs into its own outputs, and the caller, once no chunk is left unclaimed, solves again every
// chunk that a helper is still solving (a helper descheduled by other processes on the cores) and
// marks it done; the helper's result is then dropped. The caller waits only while a helper copies
// a chunk's inputs in or its outputs out (a few microseconds), since those touch the caller's
// buffers. A helper that runs on after the call returns finds every chunk done and leaves; it
// holds the shared state (counter, chunk states) itself, and reads or writes the caller's buffers
// only in those two states, which no chunk is in when the caller returns.
constexpr int64_t kChunk = 64;

enum ChunkState : int { kFree = 0, kCopying = 1, kSolving = 2, kPublishing = 3, kDone = 4 };

// For the tests (CbfrlTakeovers): a pause of each helper before its solve, as a descheduled one
// would make, and the count of chunks the caller took over from a helper.
std::atomic<int> g_stall_us{0};
std::atomic<int64_t> g_takeovers{0};

struct Chunks {
  explicit Chunks(int64_t n) : n(n), state(new std::atomic<int>[n]) {
    for (int64_t c = 0; c < n; ++c) state[c].store(kFree, std::memory_order_relaxed);
  }
  const int64_t n;
  std::unique_ptr<std::atomic<int>[]> state;
  std::atomic<int64_t> next{0};
};

// A helper's loop. W has Copy(c) (chunk c's inputs into the helper's buffers), Solve(c) (from them
// into its own outputs) and Publish(c) (its outputs into the caller's).
template <typename W>
void HelperLoop(Chunks& s, W& w) {
  for (;;) {
    const int64_t c = s.next.fetch_add(1, std::memory_order_relaxed);
    if (c >= s.n) return;
    int expected = kFree;
    if (!s.state[c].compare_exchange_strong(expected, kCopying, std::memory_order_acq_rel)) continue;
    w.Copy(c);
    s.state[c].store(kSolving, std::memory_order_release);
    const int stall = g_stall_us.load(std::memory_order_relaxed);
    if (stall > 0) std::this_thread::sleep_for(std::chrono::microseconds(stall));
    w.Solve(c);
    expected = kSolving;
    if (s.state[c].compare_exchange_strong(expected, kPublishing, std::memory_order_acq_rel)) {
      w.Publish(c);
      s.state[c].store(kDone, std::memory_order_release);
    }
  }
}

// The caller's loop: unclaimed chunks first, then every chunk not yet done, solved in place by
// in_place(c) (inputs to outputs directly).
template <typename F>
void CallerLoop(Chunks& s, F&& in_place) {
  for (;;) {
    const int64_t c = s.next.fetch_add(1, std::memory_order_relaxed);
    if (c >= s.n) break;
    int expected = kFree;
    if (s.state[c].compare_exchange_strong(expected, kDone, std::memory_order_acq_rel)) in_place(c);
  }
  for (int64_t c = 0; c < s.n; ++c) {
    for (;;) {
      int st = s.state[c].load(std::memory_order_acquire);
      if (st == kDone) break;
      if (st == kFree || st == kSolving) {
        if (s.state[c].compare_exchange_strong(st, kDone, std::memory_order_acq_rel)) {
          if (st == kSolving) g_takeovers.fetch_add(1, std::memory_order_relaxed);
          in_place(c);
          break;
        }
        continue;
      }
      std::this_thread::yield();  // a helper copying in or out of the caller's buffers
    }
  }
}

// The per-chunk work of one batch: its shapes, settings and the caller's buffers.
template <typename T>
struct Batch {
  int64_t B;
  int m, d;
  bool boxed;
  Factors f;
  int64_t max_iter;
  const T *A, *b, *u0, *lo, *hi, *tol;  // tol: null where computed from u0 (the host entry)
  T* u;
  int32_t* infeasible;
  double *correction, *violation;  // the host entry's records (null for the FFI handler)
  int8_t* active;

  int64_t Begin(int64_t c) const { return c * kChunk; }
  int64_t Size(int64_t c) const { return std::min(B, (c + 1) * kChunk) - c * kChunk; }
};

// cbfrl.projection._tolerance of û: 1000 ulps of its magnitude
template <typename T>
void Tolerances(int64_t n, int d, const T* u0, T* tol) {
  const T eps = std::numeric_limits<T>::epsilon();
  for (int64_t k = 0; k < n; ++k) {
    T umax = 0;
    for (int i = 0; i < d; ++i) umax = std::max(umax, std::abs(u0[k * d + i]));
    tol[k] = T(1e3) * eps * (1 + umax);
  }
}

// The record of cbfrl.projection._record for a solved problem: ‖u − u0‖, max(0, max_j a_j·u − b_j)
// and each row's activity, |a_j·u − b_j| ≤ 10·tol(u)·(1 + ‖a_j‖), as 1 or 0.
template <typename Flag>
void Record(int m, int d, const double* A, const double* b, const double* u0, const double* u, double* correction,
            double* violation, Flag* active) {
  const double eps = std::numeric_limits<double>::epsilon();
  double ss = 0, worst = 0, un = 0;
  for (int i = 0; i < d; ++i) {
    ss += (u[i] - u0[i]) * (u[i] - u0[i]);
    if (std::isfinite(u[i])) un = std::max(un, std::abs(u[i]));
  }
  const double tol_u = 10 * 1e3 * eps * (1 + un);
  for (int j = 0; j < m; ++j) {
    double r = 0, nn = 0;
    for (int i = 0; i < d; ++i) {
      r += A[j * d + i] * u[i];
      nn += A[j * d + i] * A[j * d + i];
    }
    r -= b[j];
    worst = std::max(worst, r);
    active[j] = std::abs(r) <= tol_u * (1 + std::sqrt(nn)) ? Flag(1) : Flag(0);
  }
  *correction = std::sqrt(ss);
  *violation = worst;
}

// Problems [0, n) of the given arrays: solved, and recorded where `correction` is not null
// (float64 only: the host entry's records).
template <typename T>
void SolveSpan(const Batch<T>& j, int64_t n, const T* A, const T* b, const T* u0, const T* lo, const T* hi,
               const T* tol, T* scratch_tol, T* u, int32_t* infeasible, double* correction, double* violation,
               int8_t* active) {
  if (tol == nullptr) {
    Tolerances(n, j.d, u0, scratch_tol);
    tol = scratch_tol;
  }
  SolveAny<T>(0, n, j.m, j.d, j.boxed, j.f, j.max_iter, A, b, u0, lo, hi, tol, u, infeasible);
  if constexpr (std::is_same_v<T, double>) {
    if (correction != nullptr) {
      for (int64_t k = 0; k < n; ++k)
        Record(j.m, j.d, A + k * j.m * j.d, b + k * j.m, u0 + k * j.d, u + k * j.d, correction + k, violation + k,
               active + k * j.m);
    }
  }
}

// A helper's buffers for chunks of `j`.
template <typename T>
struct Helper {
  explicit Helper(const Batch<T>& j)
      : j(j), A(kChunk * j.m * j.d), b(kChunk * j.m), u0(kChunk * j.d), lo(kChunk * j.d), hi(kChunk * j.d),
        tol(kChunk), u(kChunk * j.d), infeasible(kChunk), correction(kChunk), violation(kChunk),
        active(kChunk * j.m) {}
  const Batch<T> j;
  std::vector<T> A, b, u0, lo, hi, tol, u;
  std::vector<int32_t> infeasible;
  std::vector<double> correction, violation;
  std::vector<int8_t> active;
  int64_t n = 0;

  void Copy(int64_t c) {
    const int64_t k = j.Begin(c), md = int64_t(j.m) * j.d;
    n = j.Size(c);
    std::copy(j.A + k * md, j.A + (k + n) * md, A.begin());
    std::copy(j.b + k * j.m, j.b + (k + n) * j.m, b.begin());
    std::copy(j.u0 + k * j.d, j.u0 + (k + n) * j.d, u0.begin());
    std::copy(j.lo + k * j.d, j.lo + (k + n) * j.d, lo.begin());
    std::copy(j.hi + k * j.d, j.hi + (k + n) * j.d, hi.begin());
    if (j.tol) std::copy(j.tol + k, j.tol + k + n, tol.begin());
  }
  void Solve(int64_t) {
    const bool rec = j.correction != nullptr;
    SolveSpan(j, n, A.data(), b.data(), u0.data(), lo.data(), hi.data(), j.tol ? tol.data() : nullptr, tol.data(),
              u.data(), infeasible.data(), rec ? correction.data() : nullptr, violation.data(), active.data());
  }
  void Publish(int64_t c) {
    const int64_t k = j.Begin(c);
    std::copy(u.begin(), u.begin() + n * j.d, j.u + k * j.d);
    std::copy(infeasible.begin(), infeasible.begin() + n, j.infeasible + k);
    if (j.correction) {
      std::copy(correction.begin(), correction.begin() + n, j.correction + k);
      std::copy(violation.begin(), violation.begin() + n, j.violation + k);
      std::copy(active.begin(), active.begin() + n * j.m, j.active + k * j.m);
    }
  }
};

// Chunk c solved by the caller, from its inputs into its outputs.
template <typename T>
void InPlace(const Batch<T>& j, int64_t c, std::vector<T>& scratch_tol) {
  const int64_t k = j.Begin(c), n = j.Size(c), md = int64_t(j.m) * j.d;
  SolveSpan(j, n, j.A + k * md, j.b + k * j.m, j.u0 + k * j.d, j.lo + k * j.d, j.hi + k * j.d,
            j.tol ? j.tol + k : nullptr, scratch_tol.data(), j.u + k * j.d, j.infeasible + k,
            j.correction ? j.correction + k : nullptr, j.correction ? j.violation + k : nullptr,
            j.correction ? j.active + k * j.m : nullptr);
}

// The whole batch on the caller and `helpers` helpers started by `spawn(task)` (a pool's Schedule,
// or detached threads): the caller returns when every chunk is done.
//
// Helpers join only a batch of at least kPerWorker problems per worker. Below that a helper's start
// (a pool task or a thread) saves little on a quiet machine (the median call of 4096 problems took
// the same time with one helper as without), and beside busy processes a helper, or the caller
// waiting to be scheduled again after waking one, cost several times the whole solve
// (docs/measurements.md). Whether other processes are busy cannot be told cheaply enough: XLA's own
// pool threads spin after work, so the runnable count of /proc/loadavg counts them too.
constexpr int64_t kPerWorker = 8192;

template <typename T, typename Spawn>
void SolveBatch(const Batch<T>& j, int64_t helpers, Spawn&& spawn) {
  const int64_t chunks = (j.B + kChunk - 1) / kChunk;
  auto shared = std::make_shared<Chunks>(chunks);
  helpers = std::min<int64_t>({helpers, chunks - 1, j.B / kPerWorker - 1});
  for (int64_t h = 0; h < helpers; ++h) {
    spawn([shared, j]() {
      Helper<T> w(j);
      HelperLoop(*shared, w);
    });
  }
  std::vector<T> scratch_tol(kChunk);
  CallerLoop(*shared, [&](int64_t c) { InPlace(j, c, scratch_tol); });
}

template <ffi::DataType DT>
ffi::Error Project(ffi::ThreadPool pool, ffi::Buffer<DT> A, ffi::Buffer<DT> b, ffi::Buffer<DT> u0,
                   ffi::Buffer<DT> lo, ffi::Buffer<DT> hi, ffi::Buffer<DT> tol,
                   ffi::ResultBuffer<DT> u, ffi::ResultBuffer<ffi::S32> infeasible, bool boxed,
                   int64_t max_iter, double ulps, double blocking, double noise) {
  using T = ffi::NativeType<DT>;
  // leading axes are the batch (vmap adds its own in front)
  auto dims = A.dimensions();
  if (dims.size() < 3) return ffi::Error::InvalidArgument("A must have shape (..., B, m, d)");
  int64_t B = 1;
  for (size_t k = 0; k + 2 < dims.size(); ++k) B *= dims[k];
  const int m = static_cast<int>(dims[dims.size() - 2]), d = static_cast<int>(dims[dims.size() - 1]);
  if (d < 1 || d > kMaxDim) return ffi::Error::InvalidArgument("action dimension out of range");
  if (B == 0) return ffi::Error::Success();
  const Batch<T> j{B, m, d, boxed, Factors{ulps, blocking, noise}, max_iter, A.typed_data(), b.typed_data(),
                   u0.typed_data(), lo.typed_data(), hi.typed_data(), tol.typed_data(), u->typed_data(),
                   infeasible->typed_data(), nullptr, nullptr, nullptr};
  // the caller and num_threads − 1 helpers: one worker per pool thread
  SolveBatch(j, pool.num_threads() - 1, [&](auto task) { pool.Schedule(std::move(task)); });
  return ffi::Error::Success();
}

}  // namespace

#define CBFRL_BIND(DT)                  \
  ffi::Ffi::Bind()                      \
      .Ctx<ffi::ThreadPool>()           \
      .Arg<ffi::Buffer<DT>>()           \
      .Arg<ffi::Buffer<DT>>()           \
      .Arg<ffi::Buffer<DT>>()           \
      .Arg<ffi::Buffer<DT>>()           \
      .Arg<ffi::Buffer<DT>>()           \
      .Arg<ffi::Buffer<DT>>()           \
      .Ret<ffi::Buffer<DT>>()           \
      .Ret<ffi::Buffer<ffi::S32>>()     \
      .Attr<bool>("boxed")              \
      .Attr<int64_t>("max_iter")        \
      .Attr<double>("ulps")             \
      .Attr<double>("blocking")         \
      .Attr<double>("noise")

XLA_FFI_DEFINE_HANDLER_SYMBOL(CbfrlProjectF64, Project<ffi::F64>, CBFRL_BIND(ffi::F64));
XLA_FFI_DEFINE_HANDLER_SYMBOL(CbfrlProjectF32, Project<ffi::F32>, CBFRL_BIND(ffi::F32));

// A float64 batch from the host, without XLA: the path of cbfrl.project on numpy arrays, where
// copying the inputs into XLA's buffers cost more than the solve. Inputs checked by the caller
// (finite u0 and A, b without NaN or −inf, lo ≤ hi); u0, lo, hi (B, d), b (B, m), A (B, m, d).
// The solve of the batched handler (the same tolerance, iteration cap and points), on the caller
// and `threads` − 1 helper threads (SolveBatch), then each problem's record. infeasible[k] = 1
// where the set is empty: the caller computes those problems' least-violation points (and their
// records).
extern "C" int CbfrlProjectBatch(const double* factors, int64_t B, int m, int d, int boxed, const double* u0,
                                 const double* lo, const double* hi, const double* b, const double* A, int threads,
                                 double* u, double* correction, double* violation, int8_t* active,
                                 int32_t* infeasible) {
  if (d < 1 || d > kMaxDim || m < 1 || B < 0) return 1;
  if (B == 0) return 0;
  const int64_t max_iter = 4 * ((boxed ? m + 2 * d : m) + d) + 8;
  const Batch<double> j{B, m, d, boxed != 0, Factors{factors[0], factors[1], factors[2]}, max_iter, A, b, u0, lo,
                        hi, nullptr, u, infeasible, correction, violation, active};
  SolveBatch(j, threads - 1, [](auto task) { std::thread(std::move(task)).detach(); });
  return 0;
}

// One problem from the host, without XLA: the path of a Gymnasium wrapper, where the call's
// overhead is the whole cost. The same solve as the handler above, with the checks and the result
// records of cbfrl.projection and cbfrl.wrappers done here too, so Python makes one call.
//   in:  ulps, blocking, noise, margin, f32 | u0 (d) | lo (d) | hi (d) | b (m) | A (m, d)
//   out: u (d) | ‖u − u0‖ | max(0, max_j a_j·u − b'_j) | active (m, 1.0 or 0.0)
//        | max_j a_j·ũ − b_j | ‖ũ − clip(u0)‖ | ‖clip(u0) − u0‖
// The rows are solved as b'_j = b_j − margin·‖a_j‖₁ (the safety filter's allowance for rounding u
// to the action space's dtype; 0 for cbfrl.project). ũ is u rounded to float32 when f32 is 1 (the
// executed action), else u; the last three are the filter's record of ũ against the given rows.
// Returns 0 when solved; 1 for an input the general path must judge (non-finite u0 or A, NaN or
// −inf in b, NaN or crossed bounds, d out of range); 2 when the set is empty (the general path
// computes the least-violation point).
extern "C" int CbfrlProjectOne(const double* in, int m, int d, double* out) {
  if (d < 1 || d > kMaxDim || m < 0) return 1;
  const double inf = std::numeric_limits<double>::infinity();
  const double eps = std::numeric_limits<double>::epsilon();
  const Factors f{in[0], in[1], in[2]};
  const double margin = in[3];
  const bool f32 = in[4] != 0;
  const double *u0 = in + 5, *lo = u0 + d, *hi = lo + d, *b = hi + d, *A = b + m;
  double umax = 0;
  bool boxed = false;
  for (int i = 0; i < d; ++i) {
    if (!std::isfinite(u0[i]) || !(lo[i] <= hi[i]) || lo[i] == inf || hi[i] == -inf) return 1;
    umax = std::max(umax, std::abs(u0[i]));
    boxed = boxed || lo[i] > -inf || hi[i] < inf;
  }
  std::vector<double> tight(b, b + m);
  for (int j = 0; j < m; ++j) {
    if (!(b[j] > -inf)) return 1;  // NaN or −inf; +inf is a row left out
    double l1 = 0;
    for (int i = 0; i < d; ++i) {
      if (!std::isfinite(A[j * d + i])) return 1;
      l1 += std::abs(A[j * d + i]);
    }
    tight[j] -= margin * l1;
  }
  double* u = out;
  if (m == 0) {
    for (int i = 0; i < d; ++i) u[i] = std::min(std::max(u0[i], lo[i]), hi[i]);
  } else {
    // the tolerance and iteration cap of cbfrl.projection._tolerance and _active_set.solve
    const double tol = 1e3 * eps * (1 + umax);
    const int64_t max_iter = 4 * ((boxed ? m + 2 * d : m) + d) + 8;
    int32_t infeasible = 0;
    SolveAny<double>(0, 1, m, d, boxed, f, max_iter, A, tight.data(), u0, lo, hi, &tol, u, &infeasible);
    if (infeasible) return 2;
  }
  Record(m, d, A, tight.data(), u0, u, out + d, out + d + 1, out + d + 2);
  // the filter's record of the executed action ũ
  double executed[kMaxDim], moved = 0, clipped = 0, viol = m ? -inf : 0;
  for (int i = 0; i < d; ++i) {
    executed[i] = f32 ? static_cast<double>(static_cast<float>(u[i])) : u[i];
    const double c = std::min(std::max(u0[i], lo[i]), hi[i]);
    moved += (executed[i] - c) * (executed[i] - c);
    clipped += (c - u0[i]) * (c - u0[i]);
  }
  for (int j = 0; j < m; ++j) {
    double r = 0;
    for (int i = 0; i < d; ++i) r += A[j * d + i] * executed[i];
    viol = std::max(viol, r - b[j]);
  }
  double* tail = out + d + 2 + m;
  tail[0] = viol;
  tail[1] = std::sqrt(moved);
  tail[2] = std::sqrt(clipped);
  return 0;
}

// Tests only: every helper pauses `stall_us` µs before each chunk's solve from now on (0: none);
// returns the chunks the callers have taken over from helpers so far in this process.
extern "C" int64_t CbfrlTakeovers(int stall_us) {
  g_stall_us.store(stall_us);
  return g_takeovers.load();
}

// The batched dual active-set projection of cbfrl.projection, one problem at a time in C++.
//
//   u* = argmin_u ½‖u − u0‖²  s.t.  a_j·u ≤ b_j (j < m),  lo ≤ u ≤ hi           (6), (43)
//
// The same Goldfarb-Idnani method as cbfrl.projection._gi_solve, step for step: the same start
// (u0, no active row), the same choice of row (the most violated, first on ties), the same
// tolerances, the same rank-1 updates of the inverse Gram matrix and the same final refinement,
// so both paths return the same point up to rounding. Written per problem, everything lives in
// registers and L1; XLA's batched form streams the whole batch's state through memory at every
// step, which made it memory-bound on CPU (docs/design.md).
//
// An XLA FFI handler: the batch is split into blocks that run on XLA's intra-op thread pool.
#include <algorithm>
#include <atomic>
#include <cmath>
#include <condition_variable>
#include <cstdint>
#include <limits>
#include <memory>
#include <mutex>
#include <vector>

#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace {

constexpr int kMaxDim = 16;  // action dimension d; the least-violation problem uses d + 1

// The solver's rounding thresholds, in ulps of the working type: one table, the Python solver's
// (cbfrl/_active_set.py, TOLERANCES), passed in as attributes.
struct Factors {
  double ulps;      // the violation tolerance at an iterate: this many ulps of its magnitude
  double blocking;  // a multiplier direction r_k above this many ulps blocks the step
  double noise;     // a stuck problem converged if its worst violation is within this many tols
};

template <typename T>
struct Problem {
  int m, d;
  bool boxed;
  Factors f;
  const T* A;   // (m, d) rows, not yet normalised
  const T* b;   // (m,)
  const T* u0;  // (d,)
  const T* lo;  // (d,)
  const T* hi;  // (d,)
  T tol;        // violation tolerance floor
};

// Solve one problem; C and e are scratch of size m·d and m. Returns true when infeasible.
// D > 0 fixes the action dimension at compile time (loops unrolled, state in registers);
// D = 0 reads it from the problem.
template <typename T, int D>
bool Solve(const Problem<T>& P, int64_t max_iter, T* C, T* e, T* out) {
  const int m = P.m, d = D > 0 ? D : P.d;
  const T eps = std::numeric_limits<T>::epsilon();
  const T inf = std::numeric_limits<T>::infinity();
  const T zz_min = std::sqrt(eps);
  // unit rows: a zero row becomes 0·u ≤ +inf when 0 ≤ b and stays 0·u ≤ b < 0 otherwise
  for (int j = 0; j < m; ++j) {
    const T* a = P.A + j * d;
    T ss = a[0] * a[0];
    for (int i = 1; i < d; ++i) ss += a[i] * a[i];
    T norm = std::sqrt(ss);
    if (norm == 0) {
      for (int i = 0; i < d; ++i) C[j * d + i] = 0;
      e[j] = P.b[j] >= 0 ? inf : P.b[j];
    } else {
      for (int i = 0; i < d; ++i) C[j * d + i] = a[i] / norm;
      e[j] = P.b[j] / norm;
    }
  }
  T u[kMaxDim], N[kMaxDim][kMaxDim], ea[kMaxDim], G[kMaxDim][kMaxDim], lam[kMaxDim];
  bool used[kMaxDim];
  for (int k = 0; k < d; ++k) {
    u[k] = P.u0[k];
    ea[k] = lam[k] = 0;
    used[k] = false;
    for (int i = 0; i < d; ++i) N[k][i] = G[k][i] = 0;
  }
  int p = -1;
  T lam_p = 0;
  bool infeasible = false;
  const int n_rows = P.boxed ? m + 2 * d : m;
  const T sqrt_d = std::sqrt(static_cast<T>(d));
  for (int64_t it = 0; it < max_iter; ++it) {
    // tolerance at u: 1000 ulps of its magnitude, at least the floor
    T size = std::abs(u[0]);
    for (int i = 1; i < d; ++i) size = std::max(size, std::abs(u[i]));
    const T tol = std::max(P.tol, T(P.f.ulps) * eps * (1 + sqrt_d * size));
    // the most violated row (first on ties)
    T best = -inf;
    int p_new = 0;
    for (int j = 0; j < n_rows; ++j) {
      T viol;
      if (j < m) {
        const T* c = C + j * d;
        viol = c[0] * u[0];
        for (int i = 1; i < d; ++i) viol += c[i] * u[i];
        viol -= e[j];
      } else if (j < m + d) {
        viol = u[j - m] - P.hi[j - m];
      } else {
        viol = P.lo[j - m - d] - u[j - m - d];
      }
      if (j == 0 || viol > best) {
        best = viol;
        p_new = j;
      }
    }
    const T worst = best;
    if (p < 0) {
      if (best <= tol) break;  // converged
      p = p_new;
    }
    // normal and right-hand side of row p
    T n[kMaxDim], e_p;
    if (p < m) {
      for (int i = 0; i < d; ++i) n[i] = C[p * d + i];
      e_p = e[p];
    } else {
      for (int i = 0; i < d; ++i) n[i] = 0;
      if (p < m + d) {
        n[p - m] = 1;
        e_p = P.hi[p - m];
      } else {
        n[p - m - d] = -1;
        e_p = -P.lo[p - m - d];
      }
    }
    T v[kMaxDim], r[kMaxDim], z[kMaxDim];
    for (int k = 0; k < d; ++k) {
      T s = N[k][0] * n[0];
      for (int i = 1; i < d; ++i) s += N[k][i] * n[i];
      v[k] = s;
    }
    T viol_p = n[0] * u[0];
    for (int i = 1; i < d; ++i) viol_p += n[i] * u[i];
    viol_p -= e_p;
    for (int k = 0; k < d; ++k) {
      T s = G[k][0] * v[0];
      for (int j = 1; j < d; ++j) s += G[k][j] * v[j];
      r[k] = s;
    }
    T zz = 0;
    for (int i = 0; i < d; ++i) {
      T s = N[0][i] * r[0];
      for (int k = 1; k < d; ++k) s += N[k][i] * r[k];
      z[i] = n[i] - s;
      zz = i == 0 ? z[i] * z[i] : zz + z[i] * z[i];
    }
    // full step (add p), partial step (drop a row) or stop
    const bool independent = zz > zz_min;
    const T t_full = independent ? viol_p / zz : inf;
    T t_part = inf;
    int k_drop = 0, free_slot = d - 1;
    for (int k = d - 1; k >= 0; --k) {
      const bool blocking = used[k] && r[k] > T(P.f.blocking) * eps;
      const T ratio = blocking ? lam[k] / r[k] : inf;
      if (ratio <= t_part) {
        t_part = ratio;
        k_drop = k;
      }
      if (!used[k]) free_slot = k;
    }
    const T t = std::min(t_full, t_part);
    if (std::isinf(t)) {
      // z = 0 and no multiplier can shrink: infeasible, unless every violation is at rounding
      // level (a row dependent on the active ones that the iterate's drift pushed just past)
      const T noise = std::min(T(P.f.noise) * tol, std::sqrt(eps) * tol / (T(P.f.ulps) * eps));
      if (!(worst <= noise)) infeasible = true;
      break;
    }
    const bool add = t_full <= t_part;
    const int slot = add ? free_slot : k_drop;
    T g[kMaxDim];
    for (int i = 0; i < d; ++i) g[i] = G[slot][i];  // G is exactly symmetric
    const T g_kk = g[slot];
    lam_p += t;
    // add: G⁻¹ += w wᵀ/‖z‖² with w = r − e_slot; drop: G⁻¹ −= g gᵀ / g_kk
    T w[kMaxDim];
    for (int k = 0; k < d; ++k) w[k] = add ? r[k] - (k == slot ? T(1) : T(0)) : g[k];
    const T coef = 1 / (add ? zz : -g_kk);
    for (int i = 0; i < d; ++i) {
      for (int j = 0; j < d; ++j) {
        const bool cleared = !add && (i == slot || j == slot);
        G[i][j] = cleared ? T(0) : G[i][j] + w[i] * w[j] * coef;
      }
    }
    for (int i = 0; i < d; ++i) u[i] -= t * z[i];
    for (int i = 0; i < d; ++i) N[slot][i] = add ? n[i] : T(0);
    ea[slot] = add ? e_p : T(0);
    for (int k = 0; k < d; ++k) lam[k] = k == slot ? (add ? lam_p : T(0)) : lam[k] - t * r[k];
    used[slot] = add;
    if (add) {
      p = -1;
      lam_p = 0;
    }
  }
  // refinement on the final active set: u ← u − Nᵀ G⁻¹ (N u − e)
  T resid[kMaxDim], y[kMaxDim];
  for (int k = 0; k < d; ++k) {
    T s = N[k][0] * u[0];
    for (int i = 1; i < d; ++i) s += N[k][i] * u[i];
    resid[k] = used[k] ? s - ea[k] : T(0);
  }
  for (int k = 0; k < d; ++k) {
    T s = G[k][0] * resid[0];
    for (int j = 1; j < d; ++j) s += G[k][j] * resid[j];
    y[k] = s;
  }
  for (int i = 0; i < d; ++i) {
    T s = N[0][i] * y[0];
    for (int k = 1; k < d; ++k) s += N[k][i] * y[k];
    out[i] = u[i] - s;
  }
  return infeasible;
}

template <typename T, int D>
void SolveRange(int64_t begin, int64_t end, int m, int d, bool boxed, Factors f, int64_t max_iter,
                const T* A, const T* b, const T* u0, const T* lo, const T* hi, const T* tol, T* u,
                int32_t* infeasible) {
  std::vector<T> C(static_cast<size_t>(m) * d + 1), e(static_cast<size_t>(m) + 1);
  for (int64_t k = begin; k < end; ++k) {
    Problem<T> P{m, d, boxed, f, A + k * m * d, b + k * m, u0 + k * d, lo + k * d, hi + k * d, tol[k]};
    infeasible[k] = Solve<T, D>(P, max_iter, C.data(), e.data(), u + k * d);
  }
}

// Compile-time dimensions for the common sizes (actions up to 8, and 9 for the lifted
// least-violation problem); the generic loop for the rest.
template <typename T>
void SolveAny(int64_t begin, int64_t end, int m, int d, bool boxed, Factors f, int64_t max_iter,
              const T* A, const T* b, const T* u0, const T* lo, const T* hi, const T* tol, T* u,
              int32_t* infeasible) {
#define CBFRL_CASE(K) \
  case K:             \
    return SolveRange<T, K>(begin, end, m, d, boxed, f, max_iter, A, b, u0, lo, hi, tol, u, infeasible);
  switch (d) {
    CBFRL_CASE(2)
    CBFRL_CASE(3)
    CBFRL_CASE(4)
    CBFRL_CASE(5)
    CBFRL_CASE(6)
    CBFRL_CASE(7)
    CBFRL_CASE(8)
    CBFRL_CASE(9)
    default:
      return SolveRange<T, 0>(begin, end, m, d, boxed, f, max_iter, A, b, u0, lo, hi, tol, u, infeasible);
  }
#undef CBFRL_CASE
}

// Blocks of the batch on the thread pool; the caller takes blocks too and waits for the rest.
constexpr int64_t kBlock = 256;

template <ffi::DataType DT>
ffi::Error Project(ffi::ThreadPool pool, ffi::Buffer<DT> A, ffi::Buffer<DT> b, ffi::Buffer<DT> u0,
                   ffi::Buffer<DT> lo, ffi::Buffer<DT> hi, ffi::Buffer<DT> tol,
                   ffi::ResultBuffer<DT> u, ffi::ResultBuffer<ffi::S32> infeasible, bool boxed,
                   int64_t max_iter, double ulps, double blocking, double noise) {
  const Factors f{ulps, blocking, noise};
  using T = ffi::NativeType<DT>;
  // leading axes are the batch (vmap adds its own in front)
  auto dims = A.dimensions();
  if (dims.size() < 3) return ffi::Error::InvalidArgument("A must have shape (..., B, m, d)");
  int64_t B = 1;
  for (size_t k = 0; k + 2 < dims.size(); ++k) B *= dims[k];
  const int m = static_cast<int>(dims[dims.size() - 2]), d = static_cast<int>(dims[dims.size() - 1]);
  if (d < 1 || d > kMaxDim) return ffi::Error::InvalidArgument("action dimension out of range");
  // Blocks are claimed from a shared counter. The caller claims blocks too, so it never waits for
  // a task that has not started (a pool whose threads are all busy, or one thread that runs this
  // handler, cannot deadlock it): it waits only for helpers that are inside their loop, which
  // they enter before claiming a block. A helper that starts late finds no block and leaves.
  struct Shared {
    std::atomic<int64_t> next{0};
    std::atomic<int> active{0};
    std::mutex mu;
    std::condition_variable cv;
  };
  auto shared = std::make_shared<Shared>();
  const T *pA = A.typed_data(), *pb = b.typed_data(), *pu0 = u0.typed_data();
  const T *plo = lo.typed_data(), *phi = hi.typed_data(), *ptol = tol.typed_data();
  T* pu = u->typed_data();
  int32_t* pinf = infeasible->typed_data();
  auto work = [=]() {
    for (;;) {
      const int64_t begin = shared->next.fetch_add(kBlock);
      if (begin >= B) break;
      SolveAny<T>(begin, std::min(B, begin + kBlock), m, d, boxed, f, max_iter, pA, pb, pu0, plo,
                  phi, ptol, pu, pinf);
    }
  };
  const int64_t blocks = (B + kBlock - 1) / kBlock;
  const int64_t helpers = std::min<int64_t>(pool.num_threads(), blocks - 1);
  for (int64_t h = 0; h < helpers; ++h) {
    pool.Schedule([=]() {
      shared->active.fetch_add(1);
      work();
      std::lock_guard<std::mutex> lock(shared->mu);
      if (shared->active.fetch_sub(1) == 1) shared->cv.notify_all();
    });
  }
  work();  // every block is claimed when this returns
  std::unique_lock<std::mutex> lock(shared->mu);
  shared->cv.wait(lock, [&] { return shared->active.load() == 0; });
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
  // the record of cbfrl.projection._record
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
    r -= tight[j];
    worst = std::max(worst, r);
    out[d + 2 + j] = std::abs(r) <= tol_u * (1 + std::sqrt(nn)) ? 1.0 : 0.0;
  }
  out[d] = std::sqrt(ss);
  out[d + 1] = worst;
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

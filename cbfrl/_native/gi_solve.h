// The solver of cbfrl's projection kernel (gi.cc includes it): the dual active-set method per
// problem (Solve), for a few problems side by side in the lanes of one vector (SolveLanes), and
// over a range of problems at compile-time dimensions (SolveAny). gi.cc schedules the batches and
// holds the entries (XLA's FFI, ctypes).
//
//   u* = argmin_u ½‖u − u0‖²  s.t.  a_j·u ≤ b_j (j < m),  lo ≤ u ≤ hi           (6), (43)

#pragma once

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <limits>
#include <type_traits>
#include <utility>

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

// ----------------------------------------------------------------------------------------------
// L problems side by side, one in each lane of a 32-byte vector (4 in float64, 8 in float32).
//
// The same method and the same arithmetic as Solve, operation for operation and in the same order
// in every lane: branches become selects and a finished lane keeps its state, so each lane's
// point is Solve's, bit for bit. One problem's iteration is a chain of short dependent steps (dot
// products of d terms, a division, a comparison, a select); L problems in the lanes of one vector
// share each step, and its latency. Compiled where the target has 32-byte vectors (AVX); with
// 16-byte ones the lanes measured slower than Solve at (8, 20), so Solve runs alone there.
// GCC's and Clang's vector extensions.
#if defined(__AVX__)
#define CBFRL_LANES 1

template <typename T>
struct Lanes;
template <>
struct Lanes<double> {
  typedef double V __attribute__((vector_size(32)));
};
template <>
struct Lanes<float> {
  typedef float V __attribute__((vector_size(32)));
};

template <typename T>
struct Lane {
  using V = typename Lanes<T>::V;
  using M = decltype(V{} < V{});  // a comparison's result: all bits set in a true lane
  static constexpr int L = sizeof(V) / sizeof(T);

  static V Splat(T x) {
    V v;
    for (int l = 0; l < L; ++l) v[l] = x;
    return v;
  }
  static M Index(int64_t k) {
    M v;
    for (int l = 0; l < L; ++l) v[l] = k;
    return v;
  }
  static V Select(M a, V x, V y) { return a ? x : y; }
  static M Select(M a, M x, M y) { return a ? x : y; }
  // a vector of L rows of the same entry, one row per lane: {p[0][q], p[1][q], …}
  template <size_t... I>
  static V Gather(const T* const* p, int q, std::index_sequence<I...>) {
    return V{p[I][q]...};
  }
  static V Abs(V x) {  // the sign bit cleared, as std::abs
    M xi;
    std::memcpy(&xi, &x, sizeof x);
    xi &= ~Index(std::numeric_limits<decltype(xi[0] + 0)>::min());
    std::memcpy(&x, &xi, sizeof x);
    return x;
  }
  static bool Any(M a) {
    for (int l = 0; l < L; ++l)
      if (a[l]) return true;
    return false;
  }
};

// Problems k0 … k0 + L − 1 of the batch; C (m·d) and e (m) are scratch.
template <typename T, int D>
void SolveLanes(int64_t k0, int m, int d_, bool boxed, Factors f, int64_t max_iter, const T* A, const T* b,
                const T* u0, const T* lo, const T* hi, const T* tol, T* out, int32_t* infeasible_out,
                typename Lane<T>::V* C, typename Lane<T>::V* e) {
  using X = Lane<T>;
  using V = typename X::V;
  using M = typename X::M;
  constexpr int L = X::L;
  constexpr int K = D > 0 ? D : kMaxDim;
  const int d = D > 0 ? D : d_;
  const T eps = std::numeric_limits<T>::epsilon();
  const T inf = std::numeric_limits<T>::infinity();
  const V Inf = X::Splat(inf), Zero = X::Splat(0), One = X::Splat(1);
  const T zz_min = std::sqrt(eps);
  const M True = X::Index(-1);
  // the lanes' rows side by side, then scaled to unit normals as in Solve
  {
    const T *rows[L], *rhs[L];
    for (int l = 0; l < L; ++l) {
      rows[l] = A + (k0 + l) * m * d;
      rhs[l] = b + (k0 + l) * m;
    }
    for (int q = 0; q < m * d; ++q) C[q] = X::Gather(rows, q, std::make_index_sequence<L>());
    for (int j = 0; j < m; ++j) e[j] = X::Gather(rhs, j, std::make_index_sequence<L>());
  }
  for (int j = 0; j < m; ++j) {
    V* c = C + j * d;
    V ss = c[0] * c[0];
    for (int i = 1; i < d; ++i) ss += c[i] * c[i];
    V norm;
    for (int l = 0; l < L; ++l) norm[l] = std::sqrt(ss[l]);
    const M zero = norm == Zero;
    for (int i = 0; i < d; ++i) c[i] = X::Select(zero, Zero, c[i] / norm);
    e[j] = X::Select(zero, X::Select(e[j] >= Zero, Inf, e[j]), e[j] / norm);
  }
  V u[K], N[K][K], ea[K], G[K][K], lam[K], lo_[K], hi_[K], floor;
  M used[K];
  for (int l = 0; l < L; ++l) {
    for (int i = 0; i < d; ++i) {
      u[i][l] = u0[(k0 + l) * d + i];
      lo_[i][l] = lo[(k0 + l) * d + i];
      hi_[i][l] = hi[(k0 + l) * d + i];
    }
    floor[l] = tol[k0 + l];
  }
  for (int k = 0; k < d; ++k) {
    ea[k] = lam[k] = Zero;
    used[k] = ~True;
    for (int i = 0; i < d; ++i) N[k][i] = G[k][i] = Zero;
  }
  M p = X::Index(-1), live = True, infeasible = ~True;
  V lam_p = Zero;
  const T sqrt_d = std::sqrt(static_cast<T>(d));
  M index[K];
  for (int k = 0; k < d; ++k) index[k] = X::Index(k);
  const M Minus1 = X::Index(-1), Zero_i = X::Index(0), One_i = X::Index(1);
  const T ulps_eps = T(f.ulps) * eps, blocking_eps = T(f.blocking) * eps, sqrt_eps = std::sqrt(eps);
  for (int64_t it = 0; it < max_iter && X::Any(live); ++it) {
    V size = X::Abs(u[0]);
    for (int i = 1; i < d; ++i) {
      const V a = X::Abs(u[i]);
      size = X::Select(size < a, a, size);  // std::max(size, a)
    }
    V tol_u = X::Splat(ulps_eps) * (One + X::Splat(sqrt_d) * size);
    tol_u = X::Select(floor < tol_u, tol_u, floor);  // std::max(floor, tol_u)
    // the most violated row (first on ties)
    V best = Zero;
    M arg = Zero_i, jv = Zero_i;
    auto consider = [&](int j, V viol) {
      if (j == 0) {
        best = viol;
      } else {
        const M better = viol > best;
        best = X::Select(better, viol, best);
        arg = X::Select(better, jv, arg);
      }
      jv += One_i;
    };
    for (int j = 0; j < m; ++j) {
      const V* c = C + j * d;
      V viol = c[0] * u[0];
      for (int i = 1; i < d; ++i) viol += c[i] * u[i];
      consider(j, viol - e[j]);
    }
    if (boxed) {
      for (int i = 0; i < d; ++i) consider(m + i, u[i] - hi_[i]);
      for (int i = 0; i < d; ++i) consider(m + d + i, lo_[i] - u[i]);
    }
    const V worst = best;
    const M fresh = live & (p < Zero_i);
    const M converged = fresh & (worst <= tol_u);
    live &= ~converged;
    p = X::Select(fresh & ~converged, arg, p);
    if (!X::Any(live)) break;
    // normal and right-hand side of each live lane's row p
    V n[K], e_p = Zero;
    for (int i = 0; i < d; ++i) n[i] = Zero;
    for (int l = 0; l < L; ++l) {
      if (!live[l]) continue;
      const int pl = static_cast<int>(p[l]);
      if (pl < m) {
        for (int i = 0; i < d; ++i) n[i][l] = C[pl * d + i][l];
        e_p[l] = e[pl][l];
      } else if (pl < m + d) {
        n[pl - m][l] = 1;
        e_p[l] = hi_[pl - m][l];
      } else {
        n[pl - m - d][l] = -1;
        e_p[l] = -lo_[pl - m - d][l];
      }
    }
    V v[K], r[K], z[K];
    for (int k = 0; k < d; ++k) {
      V s = N[k][0] * n[0];
      for (int i = 1; i < d; ++i) s += N[k][i] * n[i];
      v[k] = s;
    }
    V viol_p = n[0] * u[0];
    for (int i = 1; i < d; ++i) viol_p += n[i] * u[i];
    viol_p -= e_p;
    for (int k = 0; k < d; ++k) {
      V s = G[k][0] * v[0];
      for (int j = 1; j < d; ++j) s += G[k][j] * v[j];
      r[k] = s;
    }
    V zz = Zero;
    for (int i = 0; i < d; ++i) {
      V s = N[0][i] * r[0];
      for (int k = 1; k < d; ++k) s += N[k][i] * r[k];
      z[i] = n[i] - s;
      zz = i == 0 ? z[i] * z[i] : zz + z[i] * z[i];
    }
    const M independent = zz > X::Splat(zz_min);
    const V t_full = X::Select(independent, viol_p / zz, Inf);
    V t_part = Inf;
    M k_drop = X::Index(0), free_slot = X::Index(d - 1);
    for (int k = d - 1; k >= 0; --k) {
      const M blocking = used[k] & (r[k] > X::Splat(blocking_eps));
      const V ratio = X::Select(blocking, lam[k] / r[k], Inf);
      const M le = ratio <= t_part;
      t_part = X::Select(le, ratio, t_part);
      k_drop = X::Select(le, index[k], k_drop);
      free_slot = X::Select(~used[k], index[k], free_slot);
    }
    const V t = X::Select(t_part < t_full, t_part, t_full);  // std::min(t_full, t_part)
    const M stop = live & (X::Abs(t) == Inf);
    if (X::Any(stop)) {
      const V a = X::Splat(T(f.noise)) * tol_u, b2 = X::Splat(sqrt_eps) * tol_u / X::Splat(ulps_eps);
      const V noise = X::Select(b2 < a, b2, a);  // std::min(a, b2)
      infeasible |= stop & ~(worst <= noise);
      live &= ~stop;
    }
    const M add = t_full <= t_part;
    const M slot = X::Select(add, free_slot, k_drop);
    V g[K], g_kk = Zero;
    for (int i = 0; i < d; ++i) g[i] = Zero;
    for (int l = 0; l < L; ++l) {
      if (!live[l]) continue;
      const int sl = static_cast<int>(slot[l]);
      for (int i = 0; i < d; ++i) g[i][l] = G[sl][i][l];
      g_kk[l] = G[sl][sl][l];
    }
    const V lam_p_new = lam_p + t;
    V w[K];
    for (int k = 0; k < d; ++k) w[k] = X::Select(add, r[k] - X::Select(slot == index[k], One, Zero), g[k]);
    const V coef = One / X::Select(add, zz, -g_kk);
    // G stays exactly symmetric (w_i w_j = w_j w_i): the upper triangle, mirrored
    const M drop = live & ~add;
    for (int i = 0; i < d; ++i) {
      const M at_i = slot == index[i];
      for (int j = i; j < d; ++j) {
        const M cleared = drop & (at_i | (slot == index[j]));
        G[i][j] = X::Select(cleared, Zero, X::Select(live, G[i][j] + w[i] * w[j] * coef, G[i][j]));
        G[j][i] = G[i][j];
      }
    }
    for (int i = 0; i < d; ++i) u[i] = X::Select(live, u[i] - t * z[i], u[i]);
    V n_new[K];
    for (int i = 0; i < d; ++i) n_new[i] = X::Select(add, n[i], Zero);
    for (int k = 0; k < d; ++k) {
      const M at = slot == index[k], here = live & at;
      for (int i = 0; i < d; ++i) N[k][i] = X::Select(here, n_new[i], N[k][i]);
      ea[k] = X::Select(here, X::Select(add, e_p, Zero), ea[k]);
      lam[k] = X::Select(live, X::Select(at, X::Select(add, lam_p_new, Zero), lam[k] - t * r[k]), lam[k]);
      used[k] = X::Select(here, add, used[k]);
    }
    lam_p = X::Select(live, X::Select(add, Zero, lam_p_new), lam_p);
    p = X::Select(live & add, Minus1, p);
  }
  // refinement on the final active set: u ← u − Nᵀ G⁻¹ (N u − e)
  V resid[K], y[K];
  for (int k = 0; k < d; ++k) {
    V s = N[k][0] * u[0];
    for (int i = 1; i < d; ++i) s += N[k][i] * u[i];
    resid[k] = X::Select(used[k], s - ea[k], Zero);
  }
  for (int k = 0; k < d; ++k) {
    V s = G[k][0] * resid[0];
    for (int j = 1; j < d; ++j) s += G[k][j] * resid[j];
    y[k] = s;
  }
  for (int i = 0; i < d; ++i) {
    V s = N[0][i] * y[0];
    for (int k = 1; k < d; ++k) s += N[k][i] * y[k];
    const V x = u[i] - s;
    for (int l = 0; l < L; ++l) out[(k0 + l) * d + i] = x[l];
  }
  for (int l = 0; l < L; ++l) infeasible_out[k0 + l] = infeasible[l] != 0;
}

#endif  // __AVX__

// Problems begin … end − 1: whole groups of L in the lanes where they are compiled and the
// dimension is fixed, the rest one at a time.
template <typename T, int D>
void SolveRange(int64_t begin, int64_t end, int m, int d, bool boxed, Factors f, int64_t max_iter,
                const T* A, const T* b, const T* u0, const T* lo, const T* hi, const T* tol, T* u,
                int32_t* infeasible) {
  int64_t k = begin;
#ifdef CBFRL_LANES
  if (D > 0 && end - begin >= Lane<T>::L) {
    using V = typename Lane<T>::V;
    constexpr int L = Lane<T>::L;
    std::vector<V> C(static_cast<size_t>(m) * d + 1), e(static_cast<size_t>(m) + 1);
    for (; k + L <= end; k += L)
      SolveLanes<T, D>(k, m, d, boxed, f, max_iter, A, b, u0, lo, hi, tol, u, infeasible, C.data(), e.data());
  }
#endif
  std::vector<T> C(static_cast<size_t>(m) * d + 1), e(static_cast<size_t>(m) + 1);
  for (; k < end; ++k) {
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

}  // namespace

// The many-row QP's active-set loop (torchcbf/qp/many_rows.py) as one CPU op:
// every element iterates on its own until it is done, with no masks, no
// per-iteration kernels and no copies of the batch's state. It is the same
// method, step for step, as many_rows.py's torch loop (Goldfarb and Idnani's
// dual method for the identity Hessian, rank-one updates of the working set's
// inverse Gram matrix, an exact recomputation every `refresh_every`
// iterations); see there for the method. It returns the final working set
// only: the answer is then recomputed differentiably in torch and certified.
//
// Constraints n_k^T z >= c_k, k < m = r + 2n: the rows (A_k, b_k), the lower
// bounds (e_j, lb_j), the upper bounds (-e_j, -ub_j).

#include <ATen/Dispatch.h>
#include <ATen/Parallel.h>
#include <ATen/core/Tensor.h>
#include <ATen/ops/empty.h>
#include <ATen/ops/zeros.h>
#include <torch/library.h>

#include <algorithm>
#include <cmath>
#include <limits>
#include <tuple>
#include <vector>

namespace {

using Outputs = std::tuple<at::Tensor, at::Tensor, at::Tensor, at::Tensor,
                           at::Tensor, at::Tensor, at::Tensor, at::Tensor,
                           at::Tensor>;

struct Options {
  int64_t slots, rounds, refresh_every;
  double q, indep_tol, ratio_tol;
};

// One element's problem (read-only views into the batch's inputs).
template <typename T>
struct Problem {
  int64_t n, r;
  const T *z_nom, *A, *b, *lb, *ub;
  T tol;
  std::vector<T> inv_norm;  // r: 1 / |A_k| (1 for a zero row)

  int64_t m() const { return r + 2 * n; }
  T rhs(int64_t k) const {
    if (k < r) return b[k];
    if (k < r + n) return lb[k - r];
    return -ub[k - r - n];
  }
  T self_term(int64_t k, double q) const { return k < r ? T(q) : T(0); }
  void normal(int64_t k, T* out) const {
    if (k < r) {
      std::copy(A + k * n, A + (k + 1) * n, out);
      return;
    }
    std::fill(out, out + n, T(0));
    out[(k - r) % n] = k < r + n ? T(1) : T(-1);
  }
};

// One element's loop state and scratch (K slots).
template <typename T>
struct State {
  int64_t n, K;
  std::vector<T> z, lam, H, W, ray;  // W: n x K, row-major
  std::vector<int64_t> idx;
  std::vector<uint8_t> act;
  int64_t p = 0;
  T lam_p = 0;
  bool has_p = false, done = false, infeasible = false, overflow = false;
  // scratch
  std::vector<T> n_p, w, rv, d, M, L, col;
  std::vector<uint8_t> in_w;
  // the active slots in slot order (inactive ones hold zeros in H and W, so
  // every sum and update skips them without changing a value)
  std::vector<int64_t> on;

  void list_active() {
    on.clear();
    for (int64_t k = 0; k < K; ++k)
      if (act[k]) on.push_back(k);
  }

  State(int64_t n_, int64_t K_, int64_t m)
      : n(n_), K(K_), z(n_), lam(K_), H(K_ * K_), W(n_ * K_), ray(K_),
        idx(K_), act(K_), n_p(n_), w(K_), rv(K_), d(n_), M(K_ * K_),
        L(K_ * K_), col(K_), in_w(m) {
    on.reserve(K_ + 1);
  }
};

// The clipped nominal; slot j < n holds coordinate j's violated bound.
template <typename T>
void start(const Problem<T>& P, State<T>& S, bool skip) {
  const int64_t n = P.n, K = S.K, r = P.r;
  std::fill(S.lam.begin(), S.lam.end(), T(0));
  std::fill(S.H.begin(), S.H.end(), T(0));
  std::fill(S.W.begin(), S.W.end(), T(0));
  std::fill(S.ray.begin(), S.ray.end(), T(0));
  std::fill(S.idx.begin(), S.idx.end(), int64_t(0));
  std::fill(S.act.begin(), S.act.end(), uint8_t(0));
  for (int64_t j = 0; j < n; ++j) {
    const T v = P.z_nom[j];
    const bool low = v < P.lb[j], high = v > P.ub[j];
    S.idx[j] = high ? r + n + j : r + j;
    S.z[j] = std::max(std::min(v, P.ub[j]), P.lb[j]);
    if (low || high) {
      S.act[j] = 1;
      S.lam[j] = std::max(high ? v - P.ub[j] : P.lb[j] - v, T(0));
      S.H[j * K + j] = T(1);
      S.W[j * K + j] = high ? T(-1) : T(1);
    }
  }
  S.p = 0;
  S.lam_p = T(0);
  S.has_p = false;
  S.done = skip;
  S.infeasible = S.overflow = false;
}

// The constraint to add: the pending one, else the most violated one
// (normalised, the first of equal ones); none violated: done.
template <typename T>
void pick(const Problem<T>& P, State<T>& S) {
  if (S.has_p || S.done) return;
  const int64_t n = P.n, r = P.r, m = P.m();
  std::fill(S.in_w.begin(), S.in_w.end(), uint8_t(0));
  for (int64_t k = 0; k < S.K; ++k)
    if (S.act[k]) S.in_w[S.idx[k]] = 1;
  T best = std::numeric_limits<T>::infinity();
  int64_t arg = 0;
  for (int64_t k = 0; k < m; ++k) {
    T v;
    if (k < r) {
      T s = 0;
      const T* a = P.A + k * n;
      for (int64_t i = 0; i < n; ++i) s += a[i] * S.z[i];
      v = (s - P.b[k]) * P.inv_norm[k];
    } else if (k < r + n) {
      v = S.z[k - r] - P.lb[k - r];
    } else {
      v = P.ub[k - r - n] - S.z[k - r - n];
    }
    if (S.in_w[k]) v = std::numeric_limits<T>::infinity();
    if (v < best) {  // strict: the first of equal ones, as torch's min
      best = v;
      arg = k;
    }
  }
  if (best < -P.tol) {
    S.p = arg;
    S.has_p = true;
  } else {
    S.done = true;
  }
}

template <typename T>
void add(State<T>& S, T delta) {
  const int64_t K = S.K, n = S.n;
  int64_t j = -1;
  for (int64_t k = 0; k < K; ++k)
    if (!S.act[k]) {
      j = k;
      break;
    }
  if (j < 0) {  // no free slot
    S.overflow = S.done = true;
    S.has_p = false;
    return;
  }
  // bordering: H + (r - e_j)(r - e_j)^T / delta (r is zero off the working set)
  S.rv[j] -= T(1);
  S.on.push_back(j);
  const T scale = T(1) / delta;
  for (int64_t a : S.on)
    for (int64_t c : S.on) S.H[a * K + c] += scale * S.rv[a] * S.rv[c];
  S.idx[j] = S.p;
  S.act[j] = 1;
  S.lam[j] = S.lam_p;
  for (int64_t i = 0; i < n; ++i) S.W[i * K + j] = S.n_p[i];
  S.lam_p = T(0);
  S.has_p = false;
}

template <typename T>
void drop(State<T>& S, int64_t l) {
  const int64_t K = S.K, n = S.n;
  for (int64_t a : S.on) S.col[a] = S.H[a * K + l];
  const T scale = T(1) / S.col[l];
  for (int64_t a : S.on)
    for (int64_t c : S.on) S.H[a * K + c] -= scale * S.col[a] * S.col[c];
  for (int64_t a : S.on) S.H[a * K + l] = S.H[l * K + a] = T(0);
  S.act[l] = 0;
  S.lam[l] = T(0);
  for (int64_t i = 0; i < n; ++i) S.W[i * K + l] = T(0);
}

// One iteration: a step towards meeting constraint p, ending in adding it
// (full step) or dropping a working constraint (partial step).
template <typename T>
void step(const Problem<T>& P, State<T>& S, const Options& o) {
  pick(P, S);
  if (S.done || !S.has_p) return;
  const int64_t n = P.n, K = S.K;
  P.normal(S.p, S.n_p.data());
  const T c_p = P.rhs(S.p), q_p = P.self_term(S.p, o.q);
  S.list_active();
  std::fill(S.w.begin(), S.w.end(), T(0));
  std::fill(S.rv.begin(), S.rv.end(), T(0));
  for (int64_t k : S.on) {  // w = W^T n_p
    T s = 0;
    for (int64_t i = 0; i < n; ++i) s += S.W[i * K + k] * S.n_p[i];
    S.w[k] = s;
  }
  T big = 0;
  for (int64_t a : S.on) {  // r = H w
    T s = 0;
    for (int64_t c : S.on) s += S.H[a * K + c] * S.w[c];
    S.rv[a] = s;
    big = std::max(big, std::abs(s));
  }
  T delta = q_p, nn = q_p, viol = q_p * S.lam_p - c_p;
  for (int64_t i = 0; i < n; ++i) {  // d = n_p - W r
    T s = 0;
    for (int64_t k : S.on) s += S.W[i * K + k] * S.rv[k];
    S.d[i] = S.n_p[i] - s;
    delta += S.d[i] * S.n_p[i];
    nn += S.n_p[i] * S.n_p[i];
    viol += S.n_p[i] * S.z[i];
  }
  const T inf = std::numeric_limits<T>::infinity();
  const bool indep = delta > T(o.indep_tol) * nn;
  const T t2 = indep ? -viol / delta : inf;
  T t1 = inf;
  int64_t l = 0;
  bool any_pos = false;
  for (int64_t k : S.on) {
    if (S.rv[k] > T(o.ratio_tol) * big) {
      any_pos = true;
      const T ratio = S.lam[k] / S.rv[k];
      if (ratio < t1) {
        t1 = ratio;
        l = k;
      }
    }
  }
  if (!indep && !any_pos) {  // the dual ray r proves infeasibility
    S.done = S.infeasible = true;
    S.ray = S.rv;
    return;
  }
  const T t = std::max(std::min(t1, t2), T(0));
  if (indep)
    for (int64_t i = 0; i < n; ++i) S.z[i] += t * S.d[i];
  for (int64_t k : S.on) S.lam[k] -= t * S.rv[k];
  S.lam_p += t;
  if (t2 <= t1)
    add(S, delta);
  else
    drop(S, l);
}

// Lower Cholesky factor of the K x K matrix M (row-major, stride K) into L;
// false where a pivot is not positive (or not finite).
template <typename T>
bool cholesky(const std::vector<T>& M, std::vector<T>& L, int64_t K) {
  std::fill(L.begin(), L.begin() + K * K, T(0));
  for (int64_t j = 0; j < K; ++j) {
    T s = M[j * K + j];
    for (int64_t k = 0; k < j; ++k) s -= L[j * K + k] * L[j * K + k];
    if (!(s > T(0)) || !std::isfinite(s)) return false;
    const T piv = std::sqrt(s);
    L[j * K + j] = piv;
    for (int64_t i = j + 1; i < K; ++i) {
      T t = M[i * K + j];
      for (int64_t k = 0; k < j; ++k) t -= L[i * K + k] * L[j * K + k];
      L[i * K + j] = t / piv;
    }
  }
  return true;
}

// H, lam and z recomputed from the working set (the rank-one updates lose
// accuracy on ill-conditioned working sets); kept where the Gram matrix is
// not numerically positive definite. On the active slots alone, compacted
// (the others hold the identity in the Gram matrix and zeros in H).
template <typename T>
void refresh(const Problem<T>& P, State<T>& S, const Options& o) {
  if (S.done) return;
  const int64_t n = P.n, K = S.K;
  S.list_active();
  const int64_t a_n = static_cast<int64_t>(S.on.size());
  for (int64_t a = 0; a < a_n; ++a)
    for (int64_t c = 0; c <= a; ++c) {
      const int64_t ka = S.on[a], kc = S.on[c];
      T s = 0;
      for (int64_t i = 0; i < n; ++i) s += S.W[i * K + ka] * S.W[i * K + kc];
      S.M[a * a_n + c] = S.M[c * a_n + a] = s;
    }
  for (int64_t a = 0; a < a_n; ++a)
    S.M[a * a_n + a] += P.self_term(S.idx[S.on[a]], o.q);
  if (!cholesky(S.M, S.L, a_n)) return;
  // H = M^{-1} on the working slots: column c solves L L^T x = e_c
  std::fill(S.M.begin(), S.M.end(), T(0));  // M is no longer needed: the new H
  std::vector<T>& H = S.M;
  for (int64_t c = 0; c < a_n; ++c) {
    std::fill(S.col.begin(), S.col.begin() + a_n, T(0));
    S.col[c] = T(1);
    for (int64_t i = c; i < a_n; ++i) {  // entries above c stay zero
      T s = S.col[i];
      for (int64_t k = c; k < i; ++k) s -= S.L[i * a_n + k] * S.col[k];
      S.col[i] = s / S.L[i * a_n + i];
    }
    for (int64_t i = a_n - 1; i >= 0; --i) {
      T s = S.col[i];
      for (int64_t k = i + 1; k < a_n; ++k) s -= S.L[k * a_n + i] * S.col[k];
      S.col[i] = s / S.L[i * a_n + i];
    }
    for (int64_t a = 0; a < a_n; ++a) H[S.on[a] * K + S.on[c]] = S.col[a];
  }
  // the point of the working set plus the pending constraint's share so far
  P.normal(S.p, S.n_p.data());
  std::vector<T>& base = S.d;
  const T share = S.has_p ? S.lam_p : T(0);
  for (int64_t i = 0; i < n; ++i) base[i] = P.z_nom[i] + share * S.n_p[i];
  for (int64_t k : S.on) {  // w = c_W - W^T base
    T s = 0;
    for (int64_t i = 0; i < n; ++i) s += S.W[i * K + k] * base[i];
    S.w[k] = P.rhs(S.idx[k]) - s;
  }
  std::fill(S.lam.begin(), S.lam.end(), T(0));
  for (int64_t a : S.on) {
    T s = 0;
    for (int64_t c : S.on) s += H[a * K + c] * S.w[c];
    S.lam[a] = s;
  }
  for (int64_t i = 0; i < n; ++i) {
    T s = 0;
    for (int64_t k : S.on) s += S.W[i * K + k] * S.lam[k];
    S.z[i] = base[i] + s;
  }
  std::swap(S.H, S.M);
}

template <typename T>
void solve_range(const at::Tensor& z_nom, const at::Tensor& A,
                 const at::Tensor& b, const at::Tensor& lb,
                 const at::Tensor& ub, const at::Tensor& tol,
                 const at::Tensor& skip, const Options& o, Outputs& out,
                 int64_t begin, int64_t end) {
  const int64_t n = z_nom.size(1), r = A.size(1), K = o.slots;
  auto [z_o, idx_o, act_o, lam_o, p_o, done_o, inf_o, over_o, ray_o] = out;
  const T* zn = z_nom.const_data_ptr<T>();
  const T* Ap = A.const_data_ptr<T>();
  const T* bp = b.const_data_ptr<T>();
  const T* lbp = lb.const_data_ptr<T>();
  const T* ubp = ub.const_data_ptr<T>();
  const T* tp = tol.const_data_ptr<T>();
  const bool* sp = skip.const_data_ptr<bool>();
  Problem<T> P{n, r, nullptr, nullptr, nullptr, nullptr, nullptr, T(0),
               std::vector<T>(r)};
  State<T> S(n, K, P.m());
  for (int64_t e = begin; e < end; ++e) {
    P.z_nom = zn + e * n;
    P.A = Ap + e * r * n;
    P.b = bp + e * r;
    P.lb = lbp + e * n;
    P.ub = ubp + e * n;
    P.tol = tp[e];
    for (int64_t k = 0; k < r; ++k) {
      T s = 0;
      for (int64_t i = 0; i < n; ++i) s += P.A[k * n + i] * P.A[k * n + i];
      const T norm = std::sqrt(s);
      P.inv_norm[k] = norm > T(0) ? T(1) / norm : T(1);
    }
    start(P, S, sp[e]);
    for (int64_t round = 0; round < o.rounds && !S.done; ++round) {
      for (int64_t s = 0; s < o.refresh_every && !S.done; ++s) step(P, S, o);
      refresh(P, S, o);
    }
    std::copy(S.z.begin(), S.z.end(), z_o.mutable_data_ptr<T>() + e * n);
    std::copy(S.idx.begin(), S.idx.end(), idx_o.mutable_data_ptr<int64_t>() + e * K);
    bool* ap = act_o.mutable_data_ptr<bool>() + e * K;
    for (int64_t k = 0; k < K; ++k) ap[k] = S.act[k] != 0;
    std::copy(S.lam.begin(), S.lam.end(), lam_o.mutable_data_ptr<T>() + e * K);
    p_o.mutable_data_ptr<int64_t>()[e] = S.p;
    done_o.mutable_data_ptr<bool>()[e] = S.done;
    inf_o.mutable_data_ptr<bool>()[e] = S.infeasible;
    over_o.mutable_data_ptr<bool>()[e] = S.overflow;
    std::copy(S.ray.begin(), S.ray.end(), ray_o.mutable_data_ptr<T>() + e * K);
  }
}

Outputs active_set(const at::Tensor& z_nom, const at::Tensor& A,
                   const at::Tensor& b, const at::Tensor& lb,
                   const at::Tensor& ub, const at::Tensor& tol,
                   const at::Tensor& skip, double q_rows, int64_t slots,
                   int64_t rounds, int64_t refresh_every, double indep_tol,
                   double ratio_tol) {
  TORCH_CHECK(z_nom.dim() == 2 && A.dim() == 3, "active_set: z_nom N x n, A N x r x n");
  const int64_t N = z_nom.size(0), n = z_nom.size(1);
  TORCH_CHECK(slots >= n, "active_set: slots must be at least n");
  auto zc = z_nom.contiguous(), Ac = A.contiguous(), bc = b.contiguous();
  auto lbc = lb.contiguous(), ubc = ub.contiguous(), tc = tol.contiguous();
  auto sc = skip.contiguous();
  auto f = z_nom.options();
  auto i64 = f.dtype(at::kLong), b8 = f.dtype(at::kBool);
  Outputs out{at::empty({N, n}, f),        at::empty({N, slots}, i64),
              at::empty({N, slots}, b8),   at::empty({N, slots}, f),
              at::empty({N}, i64),         at::empty({N}, b8),
              at::empty({N}, b8),          at::empty({N}, b8),
              at::empty({N, slots}, f)};
  const Options o{slots, rounds, refresh_every, q_rows, indep_tol, ratio_tol};
  AT_DISPATCH_FLOATING_TYPES(z_nom.scalar_type(), "active_set", [&] {
    // a few elements per task: they take from a few to tens of iterations
    at::parallel_for(0, N, 8, [&](int64_t begin, int64_t end) {
      solve_range<scalar_t>(zc, Ac, bc, lbc, ubc, tc, sc, o, out, begin, end);
    });
  });
  return out;
}

}  // namespace

TORCH_LIBRARY(torchcbf, m) {
  m.def(
      "active_set(Tensor z_nom, Tensor A, Tensor b, Tensor lb, Tensor ub, "
      "Tensor tol, Tensor skip, float q_rows, int slots, int rounds, "
      "int refresh_every, float indep_tol, float ratio_tol) -> (Tensor z, "
      "Tensor idx, Tensor act, Tensor lam, Tensor p, Tensor done, "
      "Tensor infeasible, Tensor overflow, Tensor ray)");
}

TORCH_LIBRARY_IMPL(torchcbf, CPU, m) { m.impl("active_set", &active_set); }

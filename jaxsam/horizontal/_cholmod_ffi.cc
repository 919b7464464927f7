// jaxsam: CHOLMOD sparse Cholesky as an XLA FFI custom call (CPU).
//
// jaxsam_cholmod(data, rhs, indptr, indices) -> (x, logdet)
//   data:    f64[>= nnz]  the lower triangle of a symmetric matrix H in CSC order (nnz = indptr[n];
//            entries after it are ignored: padding)
//   rhs:     f64[n, m] or f64[n]  (row-major)
//   indptr:  s32[n + 1], indices: s32[>= nnz]  the CSC pattern of tril(H)
//   x = H^-1 rhs, logdet = log det H; both NaN when H is not positive definite.
//
// The AMD ordering and symbolic analysis are computed once per pattern (a hash of indptr and
// indices) and kept for the process (at most 16 patterns, then all are dropped); each call is
// a numeric refactorisation (simplicial LDL^T) and the solves. Built at first use by jaxsam.horizontal.cholmod (g++, system
// SuiteSparse), loaded with ctypes and registered with jax.ffi.register_ffi_target.

#include <cholmod.h>

#include <cmath>
#include <cstdint>
#include <cstring>
#include <limits>
#include <mutex>
#include <unordered_map>
#include <vector>

#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace {

struct State {
  cholmod_common c;
  cholmod_sparse* A = nullptr;
  cholmod_factor* L = nullptr;
  std::vector<int32_t> p, i;  // the pattern, to tell hash collisions apart
};

std::mutex mu;
std::unordered_map<uint64_t, State*> states;

constexpr size_t kMaxPatterns = 16;  // symbolic analyses kept per process

void free_state(State* s) {
  if (s->L != nullptr) cholmod_free_factor(&s->L, &s->c);
  if (s->A != nullptr) cholmod_free_sparse(&s->A, &s->c);
  cholmod_finish(&s->c);
  delete s;
}

uint64_t pattern_hash(const int32_t* p, int64_t np1, const int32_t* idx, int64_t nnz) {
  uint64_t h = 1469598103934665603ull;
  auto mix = [&h](uint64_t v) { h ^= v + 0x9e3779b97f4a7c15ull + (h << 6) + (h >> 2); };
  mix(static_cast<uint64_t>(np1));
  mix(static_cast<uint64_t>(nnz));
  for (int64_t k = 0; k < np1; ++k) mix(static_cast<uint32_t>(p[k]));
  for (int64_t k = 0; k < nnz; ++k) mix(static_cast<uint32_t>(idx[k]));
  return h;
}

bool same_pattern(const State* s, const int32_t* p, int64_t n, const int32_t* idx, int64_t nnz) {
  return static_cast<int64_t>(s->i.size()) == nnz && static_cast<int64_t>(s->p.size()) == n + 1 &&
         std::memcmp(s->p.data(), p, (n + 1) * sizeof(int32_t)) == 0 &&
         std::memcmp(s->i.data(), idx, nnz * sizeof(int32_t)) == 0;
}

// A valid CSC pattern of an n x n lower triangle: indptr from 0 rising to nnz, each column's
// rows strictly increasing inside [0, n). Checked once per new pattern, before CHOLMOD reads it.
bool valid_pattern(const int32_t* p, int64_t n, const int32_t* idx, int64_t nnz) {
  if (p[0] != 0 || p[n] != nnz) return false;
  for (int64_t j = 0; j < n; ++j) {
    if (p[j + 1] < p[j]) return false;
    for (int64_t k = p[j]; k < p[j + 1]; ++k)
      if (idx[k] < 0 || idx[k] >= n || (k > p[j] && idx[k] <= idx[k - 1])) return false;
  }
  return true;
}

State* last = nullptr;  // the pattern of the previous call: an LM loop repeats it, no hash needed

State* state_for(const int32_t* p, int64_t n, const int32_t* idx, int64_t nnz) {
  if (last != nullptr && same_pattern(last, p, n, idx, nnz)) return last;
  uint64_t h = pattern_hash(p, n + 1, idx, nnz);
  auto it = states.find(h);
  if (it != states.end()) {
    // a hash collision between two patterns: refuse rather than mix them up
    return same_pattern(it->second, p, n, idx, nnz) ? (last = it->second) : nullptr;
  }
  if (states.size() >= kMaxPatterns) {  // many structures in one process: start over
    for (auto& kv : states) free_state(kv.second);
    states.clear();
    last = nullptr;
  }
  State* s = new State;
  cholmod_start(&s->c);
  s->c.print = 0;
  s->c.error_handler = nullptr;
  s->c.supernodal = CHOLMOD_SIMPLICIAL;
  s->c.final_ll = 0;
  s->c.nmethods = 1;
  s->c.method[0].ordering = CHOLMOD_AMD;
  s->c.postorder = 1;
  s->A = cholmod_allocate_sparse(n, n, nnz, 1, 1, -1, CHOLMOD_REAL, &s->c);
  if (s->A == nullptr) { free_state(s); return nullptr; }
  int* Ap = static_cast<int*>(s->A->p);
  int* Ai = static_cast<int*>(s->A->i);
  for (int64_t k = 0; k <= n; ++k) Ap[k] = p[k];
  for (int64_t k = 0; k < nnz; ++k) Ai[k] = idx[k];
  std::memset(s->A->x, 0, nnz * sizeof(double));
  s->L = cholmod_analyze(s->A, &s->c);
  if (s->L == nullptr) { free_state(s); return nullptr; }
  s->p.assign(p, p + n + 1);
  s->i.assign(idx, idx + nnz);
  states[h] = s;
  return last = s;
}

ffi::Error CholmodImpl(ffi::Buffer<ffi::F64> data, ffi::Buffer<ffi::F64> rhs,
                       ffi::Buffer<ffi::S32> indptr, ffi::Buffer<ffi::S32> indices,
                       ffi::ResultBuffer<ffi::F64> x, ffi::ResultBuffer<ffi::F64> logdet) {
  const int64_t n = static_cast<int64_t>(indptr.element_count()) - 1;
  const int64_t total = static_cast<int64_t>(rhs.element_count());
  if (n < 1 || total % n != 0)
    return ffi::Error(ffi::ErrorCode::kInvalidArgument, "jaxsam_cholmod: inconsistent shapes");
  // the stored entries are indptr[n]; indices and data may be longer (padded to a bucket)
  const int64_t nnz = static_cast<int64_t>(indptr.typed_data()[n]);
  if (nnz < 0 || nnz > static_cast<int64_t>(indices.element_count()) ||
      nnz > static_cast<int64_t>(data.element_count()))
    return ffi::Error(ffi::ErrorCode::kInvalidArgument, "jaxsam_cholmod: indptr[n] exceeds the entries given");
  const int64_t m = total / n;
  double* out = x->typed_data();
  double* ld = logdet->typed_data();
  const double nan = std::numeric_limits<double>::quiet_NaN();
  std::lock_guard<std::mutex> lock(mu);
  if ((last == nullptr || !same_pattern(last, indptr.typed_data(), n, indices.typed_data(), nnz)) &&
      !valid_pattern(indptr.typed_data(), n, indices.typed_data(), nnz))
    return ffi::Error(ffi::ErrorCode::kInvalidArgument,
                      "jaxsam_cholmod: indptr / indices are not a sorted CSC pattern of an n x n matrix");
  State* s = state_for(indptr.typed_data(), n, indices.typed_data(), nnz);
  if (s == nullptr)
    return ffi::Error(ffi::ErrorCode::kInternal, "jaxsam_cholmod: CHOLMOD analysis failed");
  const double* d = data.typed_data();
  bool ok = true;
  double* Ax = static_cast<double*>(s->A->x);
  for (int64_t k = 0; k < nnz; ++k) {
    Ax[k] = d[k];
    ok = ok && std::isfinite(d[k]);
  }
  if (ok) ok = cholmod_factorize(s->A, s->L, &s->c) && s->c.status == CHOLMOD_OK &&
               s->L->minor == static_cast<size_t>(n);
  double sum = 0.0;
  if (ok) {  // simplicial: the diagonal entry of column j is first (D_j for LDL^T, L_jj for LL^T)
    const int* Lp = static_cast<const int*>(s->L->p);
    const double* Lx = static_cast<const double*>(s->L->x);
    for (int64_t j = 0; j < n; ++j) {
      double v = Lx[Lp[j]];
      if (!(v > 0.0)) { ok = false; break; }
      sum += s->L->is_ll ? 2.0 * std::log(v) : std::log(v);
    }
  }
  if (!ok) {
    for (int64_t k = 0; k < total; ++k) out[k] = nan;
    *ld = nan;
    return ffi::Error::Success();
  }
  cholmod_dense* B = cholmod_allocate_dense(n, m, n, CHOLMOD_REAL, &s->c);
  if (B == nullptr) return ffi::Error(ffi::ErrorCode::kInternal, "jaxsam_cholmod: out of memory");
  double* Bx = static_cast<double*>(B->x);
  const double* r = rhs.typed_data();
  for (int64_t a = 0; a < n; ++a)
    for (int64_t b = 0; b < m; ++b) Bx[a + b * n] = r[a * m + b];
  cholmod_dense* X = cholmod_solve(CHOLMOD_A, s->L, B, &s->c);
  if (X == nullptr) {
    cholmod_free_dense(&B, &s->c);
    return ffi::Error(ffi::ErrorCode::kInternal, "jaxsam_cholmod: CHOLMOD solve failed");
  }
  const double* Xx = static_cast<const double*>(X->x);
  for (int64_t a = 0; a < n; ++a)
    for (int64_t b = 0; b < m; ++b) out[a * m + b] = Xx[a + b * n];
  *ld = sum;
  cholmod_free_dense(&X, &s->c);
  cholmod_free_dense(&B, &s->c);
  return ffi::Error::Success();
}

}  // namespace

XLA_FFI_DEFINE_HANDLER_SYMBOL(JaxsamCholmod, CholmodImpl,
                              ffi::Ffi::Bind()
                                  .Arg<ffi::Buffer<ffi::F64>>()
                                  .Arg<ffi::Buffer<ffi::F64>>()
                                  .Arg<ffi::Buffer<ffi::S32>>()
                                  .Arg<ffi::Buffer<ffi::S32>>()
                                  .Ret<ffi::Buffer<ffi::F64>>()
                                  .Ret<ffi::Buffer<ffi::F64>>());

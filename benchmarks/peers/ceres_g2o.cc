// ceres_g2o: a small 2-D g2o pose-graph / landmark driver for Ceres (jaxsam issue 18, peers).
//
//   ceres_g2o FILE.g2o [--init file|odometry] [--max-iters N] [--threads T] [--out OUT.txt]
//
// Reads VERTEX_SE2, VERTEX_XY, EDGE_SE2 (x y theta + upper-triangular 3x3 information) and
// EDGE_SE2_XY (x y + upper-triangular 2x2 information); other records are counted and
// skipped. The cost is g2o's (and jaxsam's `between` / `point` factors):
//
//   EDGE_SE2    e = t2v(z^-1 (x_i^-1 x_j)), angle wrapped to (-pi, pi]
//   EDGE_SE2_XY e = R_i^T (l - t_i) - z
//
// whitened by W with W^T W = Omega (W upper triangular, the Cholesky factor jaxsam uses),
// residual W e, autodiff. Parameters are (x, y, theta) and (x, y) blocks, updated
// additively (as jaxsam's vector parameterisation). The first pose (lowest id) is held
// constant (gauge). LM, SPARSE_NORMAL_CHOLESKY (SuiteSparse), one thread,
// function_tolerance 1e-10, gradient / parameter tolerance 1e-12, 200 iterations.
//
// --init odometry: poses without VERTEX lines (edge-only files such as M3500) start from
// the odometry composition x_0 = identity, x_k = x_{k-1} (+) z(k-1 -> k); it is an error
// if some pose id k > min id has no edge k-1 -> k.
//
// Prints one JSON line: file, solve_s (wall time of ceres::Solve only, excluding reading
// and building), build_s, iterations (Ceres's successful+unsuccessful steps), initial and
// final cost as chi2 = sum of squared whitened residuals = 2 x Ceres's 0.5-scaled cost,
// termination, peak RSS (MB, VmHWM).
#include <ceres/ceres.h>
#include <sys/resource.h>

#include <array>
#include <chrono>
#include <cstdlib>
#include <cmath>
#include <cstdio>
#include <cstring>
#include <fstream>
#include <iostream>
#include <map>
#include <sstream>
#include <string>
#include <vector>

namespace {

struct Pose { double x, y, t; };

struct Se2Edge { long i, j; double z[3]; double W[9]; };   // W row-major, upper triangular
struct XyEdge { long i, l; double z[2]; double W[4]; };

// Upper-triangular W with W^T W = Omega (Omega given by its upper triangle, row-major).
bool SqrtInfo(int d, const double* upper, double* W) {
  double om[9] = {0};
  int k = 0;
  for (int r = 0; r < d; ++r)
    for (int c = r; c < d; ++c) { om[r * d + c] = upper[k]; om[c * d + r] = upper[k]; ++k; }
  // Cholesky L L^T = Omega (lower), W = L^T.
  double L[9] = {0};
  for (int j = 0; j < d; ++j) {
    double s = om[j * d + j];
    for (int p = 0; p < j; ++p) s -= L[j * d + p] * L[j * d + p];
    if (!(s > 0)) return false;
    L[j * d + j] = std::sqrt(s);
    for (int i = j + 1; i < d; ++i) {
      double t = om[i * d + j];
      for (int p = 0; p < j; ++p) t -= L[i * d + p] * L[j * d + p];
      L[i * d + j] = t / L[j * d + j];
    }
  }
  for (int r = 0; r < d; ++r)
    for (int c = 0; c < d; ++c) W[r * d + c] = L[c * d + r];
  return true;
}

inline double Value(double a) { return a; }
template <typename T, int N>
double Value(const ceres::Jet<T, N>& a) { return a.a; }

template <typename T>
T WrapAngle(const T& a) {
  // (-pi, pi]: a - 2 pi ceil((a - pi) / (2 pi)); derivative 1 (ceil is piecewise constant).
  const double two_pi = 2.0 * M_PI;
  const double k = std::ceil((Value(a) - M_PI) / two_pi);
  return a - T(two_pi * k);
}

// A measurement z (NZ values) and its whitening matrix W (row-major, NW values).
template <int NZ, int NW>
struct Whitened {
  Whitened(const double* z, const double* W) {
    std::memcpy(z_, z, sizeof z_);
    std::memcpy(W_, W, sizeof W_);
  }
  double z_[NZ], W_[NW];
};

// The point (x, y) in the frame of pose xi: R_i^T ((x, y) - t_i).
template <typename T>
void InPoseFrame(const T* xi, const T& x, const T& y, T* px, T* py) {
  using std::cos; using std::sin;
  const T c = cos(xi[2]), s = sin(xi[2]);
  const T dx = x - xi[0], dy = y - xi[1];
  *px = c * dx + s * dy;
  *py = -s * dx + c * dy;
}

// g2o EDGE_SE2 error t2v(z^-1 (x_i^-1 x_j)), whitened.
struct Se2Residual : Whitened<3, 9> {
  using Whitened::Whitened;
  template <typename T>
  bool operator()(const T* xi, const T* xj, T* res) const {
    T px, py;  // d = x_i^-1 x_j
    InPoseFrame(xi, xj[0], xj[1], &px, &py);
    const T pt = xj[2] - xi[2];
    // e = z^-1 d
    const double cz = std::cos(z_[2]), sz = std::sin(z_[2]);
    const T ex = cz * (px - z_[0]) + sz * (py - z_[1]);
    const T ey = -sz * (px - z_[0]) + cz * (py - z_[1]);
    const T et = WrapAngle(T(pt - z_[2]));
    for (int r = 0; r < 3; ++r) res[r] = W_[r * 3 + 0] * ex + W_[r * 3 + 1] * ey + W_[r * 3 + 2] * et;
    return true;
  }
};

// g2o EDGE_SE2_XY error R_i^T (l - t_i) - z, whitened.
struct XyResidual : Whitened<2, 4> {
  using Whitened::Whitened;
  template <typename T>
  bool operator()(const T* xi, const T* l, T* res) const {
    T px, py;
    InPoseFrame(xi, l[0], l[1], &px, &py);
    const T ex = px - z_[0], ey = py - z_[1];
    res[0] = W_[0] * ex + W_[1] * ey;
    res[1] = W_[2] * ex + W_[3] * ey;
    return true;
  }
};

// Peak resident set of this program: VmHWM of /proc/self/status (reset by exec, unlike
// getrusage's ru_maxrss, which keeps the forking parent's peak); ru_maxrss elsewhere.
long PeakRssKb() {
  std::ifstream st("/proc/self/status");
  std::string key;
  long kb;
  while (st >> key) {
    if (key == "VmHWM:" && st >> kb) return kb;
    st.ignore(1 << 20, '\n');
  }
  struct rusage ru;
  getrusage(RUSAGE_SELF, &ru);
  return ru.ru_maxrss;
}

std::string JsonEscape(const std::string& s) {
  std::string o;
  for (char c : s) {
    if (c == '"' || c == '\\') { o += '\\'; o += c; }
    else if (static_cast<unsigned char>(c) < 0x20) o += ' ';
    else o += c;
  }
  return o;
}

int Usage() {
  std::fprintf(stderr,
               "usage: ceres_g2o FILE.g2o [--init file|odometry] [--max-iters N] [--threads T] "
               "[--out OUT.txt]\n");
  return 2;
}

}  // namespace

int main(int argc, char** argv) {
  std::string path, init = "file", out_path;
  int max_iters = 200, threads = 1;
  for (int a = 1; a < argc; ++a) {
    std::string s = argv[a];
    auto next = [&]() -> std::string {
      if (a + 1 >= argc) { std::fprintf(stderr, "ceres_g2o: %s needs a value\n", s.c_str()); std::exit(2); }
      return argv[++a];
    };
    if (s == "--init") init = next();
    else if (s == "--max-iters") max_iters = std::stoi(next());
    else if (s == "--threads") threads = std::stoi(next());
    else if (s == "--out") out_path = next();
    else if (s == "-h" || s == "--help") { Usage(); return 0; }
    else if (!s.empty() && s[0] == '-') return Usage();
    else path = s;
  }
  if (path.empty() || (init != "file" && init != "odometry")) return Usage();

  auto t_read = std::chrono::steady_clock::now();
  std::ifstream in(path);
  if (!in) { std::fprintf(stderr, "ceres_g2o: cannot read %s\n", path.c_str()); return 2; }
  std::map<long, Pose> poses;
  std::map<long, std::array<double, 2>> points;
  std::vector<Se2Edge> se2;
  std::vector<XyEdge> xy;
  std::map<std::string, long> skipped;
  std::string line;
  long lineno = 0;
  while (std::getline(in, line)) {
    ++lineno;
    std::istringstream ss(line);
    std::string tag;
    if (!(ss >> tag) || tag[0] == '#') continue;
    bool ok = true;
    if (tag == "VERTEX_SE2") {
      long id; Pose p;
      ok = static_cast<bool>(ss >> id >> p.x >> p.y >> p.t);
      if (ok) poses[id] = p;
    } else if (tag == "VERTEX_XY") {
      long id; std::array<double, 2> p;
      ok = static_cast<bool>(ss >> id >> p[0] >> p[1]);
      if (ok) points[id] = p;
    } else if (tag == "EDGE_SE2") {
      Se2Edge e; double up[6];
      ok = static_cast<bool>(ss >> e.i >> e.j >> e.z[0] >> e.z[1] >> e.z[2]);
      for (int k = 0; ok && k < 6; ++k) ok = static_cast<bool>(ss >> up[k]);
      ok = ok && SqrtInfo(3, up, e.W);
      if (ok) se2.push_back(e);
    } else if (tag == "EDGE_SE2_XY") {
      XyEdge e; double up[3];
      ok = static_cast<bool>(ss >> e.i >> e.l >> e.z[0] >> e.z[1] >> up[0] >> up[1] >> up[2]);
      ok = ok && SqrtInfo(2, up, e.W);
      if (ok) xy.push_back(e);
    } else {
      ++skipped[tag];
    }
    if (!ok) {
      std::fprintf(stderr, "ceres_g2o: %s:%ld: malformed %s line (or information not PD)\n",
                   path.c_str(), lineno, tag.c_str());
      return 2;
    }
  }
  for (auto& kv : skipped)
    std::fprintf(stderr, "ceres_g2o: skipped %ld %s records\n", kv.second, kv.first.c_str());

  // Edge-only files: create the pose vertices the edges name.
  std::map<long, bool> missing;
  for (auto& e : se2) {
    for (long id : {e.i, e.j})
      if (!poses.count(id)) missing[id] = true;
  }
  for (auto& e : xy)
    if (!poses.count(e.i)) missing[e.i] = true;
  if (!missing.empty()) {
    if (init != "odometry") {
      std::fprintf(stderr, "ceres_g2o: %zu pose ids have no VERTEX_SE2 line (e.g. %ld); "
                   "add --init odometry\n", missing.size(), missing.begin()->first);
      return 2;
    }
    std::map<long, const Se2Edge*> odo;  // k -> edge (k-1 -> k)
    for (auto& e : se2)
      if (e.j == e.i + 1 && !odo.count(e.j)) odo[e.j] = &e;
    long lo = missing.begin()->first, hi = missing.rbegin()->first;
    if (!poses.empty()) lo = std::min(lo, poses.begin()->first);
    if (!poses.count(lo)) poses[lo] = Pose{0, 0, 0};
    for (long k = lo + 1; k <= hi; ++k) {
      if (poses.count(k) && !missing.count(k)) continue;
      auto it = odo.find(k);
      if (it == odo.end() || !poses.count(k - 1)) {
        std::fprintf(stderr, "ceres_g2o: --init odometry: no edge %ld -> %ld\n", k - 1, k);
        return 2;
      }
      const Pose& a = poses[k - 1];
      const double* z = it->second->z;
      const double c = std::cos(a.t), s = std::sin(a.t);
      double t = a.t + z[2];
      poses[k] = Pose{a.x + c * z[0] - s * z[1], a.y + s * z[0] + c * z[1],
                      std::atan2(std::sin(t), std::cos(t))};
    }
  }
  for (auto& e : xy) {
    if (!points.count(e.l)) {
      std::fprintf(stderr, "ceres_g2o: EDGE_SE2_XY to unknown point %ld\n", e.l);
      return 2;
    }
  }
  if (poses.empty()) { std::fprintf(stderr, "ceres_g2o: no poses\n"); return 2; }
  double read_s = std::chrono::duration<double>(std::chrono::steady_clock::now() - t_read).count();

  auto t_build = std::chrono::steady_clock::now();
  ceres::Problem::Options popts;
  ceres::Problem problem(popts);
  for (auto& e : se2) {
    auto* cost = new ceres::AutoDiffCostFunction<Se2Residual, 3, 3, 3>(new Se2Residual(e.z, e.W));
    problem.AddResidualBlock(cost, nullptr, &poses[e.i].x, &poses[e.j].x);
  }
  for (auto& e : xy) {
    auto* cost = new ceres::AutoDiffCostFunction<XyResidual, 2, 3, 2>(new XyResidual(e.z, e.W));
    problem.AddResidualBlock(cost, nullptr, &poses[e.i].x, points[e.l].data());
  }
  const long gauge = poses.begin()->first;
  if (problem.HasParameterBlock(&poses[gauge].x)) problem.SetParameterBlockConstant(&poses[gauge].x);

  ceres::Solver::Options opts;
  opts.minimizer_type = ceres::TRUST_REGION;
  opts.trust_region_strategy_type = ceres::LEVENBERG_MARQUARDT;
  opts.linear_solver_type = ceres::SPARSE_NORMAL_CHOLESKY;
  opts.sparse_linear_algebra_library_type = ceres::SUITE_SPARSE;
  opts.num_threads = threads;
  opts.max_num_iterations = max_iters;
  opts.function_tolerance = 1e-10;
  opts.gradient_tolerance = 1e-12;
  opts.parameter_tolerance = 1e-12;
  opts.minimizer_progress_to_stdout = false;
  opts.logging_type = ceres::SILENT;
  double build_s = std::chrono::duration<double>(std::chrono::steady_clock::now() - t_build).count();

  ceres::Solver::Summary summary;
  auto t0 = std::chrono::steady_clock::now();
  ceres::Solve(opts, &problem, &summary);
  double solve_s = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();

  if (!out_path.empty()) {
    std::ofstream out(out_path);
    out.precision(17);
    for (auto& kv : poses)
      out << "VERTEX_SE2 " << kv.first << " " << kv.second.x << " " << kv.second.y << " "
          << kv.second.t << "\n";
    for (auto& kv : points)
      out << "VERTEX_XY " << kv.first << " " << kv.second[0] << " " << kv.second[1] << "\n";
  }
  std::printf(
      "{\"solver\": \"ceres\", \"file\": \"%s\", \"init\": \"%s\", \"poses\": %zu, \"points\": %zu, "
      "\"edges_se2\": %zu, \"edges_xy\": %zu, \"read_s\": %.6f, \"build_s\": %.6f, \"solve_s\": %.6f, "
      "\"iterations\": %d, \"successful_steps\": %d, \"initial_cost\": %.17g, \"final_cost\": %.17g, "
      "\"termination\": \"%s\", \"linear_solver\": \"%s\", \"threads\": %d, \"ceres\": \"%s\", "
      "\"peak_rss_mb\": %.1f}\n",
      JsonEscape(path).c_str(), init.c_str(), poses.size(), points.size(), se2.size(), xy.size(),
      read_s, build_s, solve_s,
      summary.num_successful_steps + summary.num_unsuccessful_steps, summary.num_successful_steps,
      2.0 * summary.initial_cost, 2.0 * summary.final_cost,
      ceres::TerminationTypeToString(summary.termination_type),
      ceres::LinearSolverTypeToString(summary.linear_solver_type_used), summary.num_threads_used,
      CERES_VERSION_STRING, PeakRssKb() / 1024.0);
  return summary.IsSolutionUsable() ? 0 : 1;
}

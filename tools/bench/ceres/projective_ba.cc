// The peer of armcal's projective bundle adjustment for `armcal-bench bundle`: the same
// problem (read from a file armcal writes), the same parameterisation (cameras as unit
// 12-vectors, points as unit 4-vectors, both on Ceres's SphereManifold; camera 0 constant),
// Levenberg-Marquardt with the Schur complement, the same thread count and iteration count.
// Build: tools/bench/ceres/build.sh.
// Usage: projective_ba PROBLEM THREADS ITERATIONS [dense_schur|sparse_schur]
#include <ceres/ceres.h>
#include <ceres/manifold.h>

#include <chrono>
#include <cstdio>
#include <fstream>
#include <iostream>
#include <string>
#include <vector>

struct Reprojection {
  Reprojection(double x, double y) : x(x), y(y) {}
  template <typename T>
  bool operator()(const T* p, const T* s, T* r) const {
    T h0 = p[0] * s[0] + p[1] * s[1] + p[2] * s[2] + p[3] * s[3];
    T h1 = p[4] * s[0] + p[5] * s[1] + p[6] * s[2] + p[7] * s[3];
    T h2 = p[8] * s[0] + p[9] * s[1] + p[10] * s[2] + p[11] * s[3];
    r[0] = h0 / h2 - x;
    r[1] = h1 / h2 - y;
    return true;
  }
  double x, y;
};

int main(int argc, char** argv) {
  if (argc < 4) {
    std::cerr << "usage: projective_ba PROBLEM THREADS ITERATIONS [dense_schur|sparse_schur]\n";
    return 2;
  }
  std::ifstream in(argv[1]);
  int nc, np, no;
  in >> nc >> np >> no;
  std::vector<double> cams(12 * nc), pts(4 * np);
  for (auto& v : cams) in >> v;
  for (auto& v : pts) in >> v;
  ceres::Problem problem;
  for (int c = 0; c < nc; ++c) problem.AddParameterBlock(&cams[12 * c], 12, new ceres::SphereManifold<12>());
  for (int j = 0; j < np; ++j) problem.AddParameterBlock(&pts[4 * j], 4, new ceres::SphereManifold<4>());
  problem.SetParameterBlockConstant(&cams[0]);
  for (int k = 0; k < no; ++k) {
    int c, j;
    double x, y;
    in >> c >> j >> x >> y;
    problem.AddResidualBlock(new ceres::AutoDiffCostFunction<Reprojection, 2, 12, 4>(new Reprojection(x, y)), nullptr,
                             &cams[12 * c], &pts[4 * j]);
  }
  ceres::Solver::Options o;
  std::string linear = argc > 4 ? argv[4] : "dense_schur";
  if (linear == "sparse_schur") {
    o.linear_solver_type = ceres::SPARSE_SCHUR;
  } else if (linear == "dense_schur") {
    o.linear_solver_type = ceres::DENSE_SCHUR;
  } else {
    std::cerr << "unknown linear solver " << linear << "\n";
    return 2;
  }
  o.num_threads = std::atoi(argv[2]);
  o.max_num_iterations = std::atoi(argv[3]);
  o.function_tolerance = 0;
  o.gradient_tolerance = 0;
  o.parameter_tolerance = 0;
  o.minimizer_progress_to_stdout = false;
  ceres::Solver::Summary s;
  ceres::Solve(o, &problem, &s);
  int iterations = s.num_successful_steps + s.num_unsuccessful_steps;
  std::printf("iterations %d total_s %.6f per_iteration_s %.6f initial_rms %.6f final_rms %.6f\n", iterations,
              s.minimizer_time_in_seconds, s.minimizer_time_in_seconds / std::max(1, iterations),
              std::sqrt(2 * s.initial_cost / no), std::sqrt(2 * s.final_cost / no));
  return 0;
}

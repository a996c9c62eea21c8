//! Levenberg-Marquardt: one driver, one damping and stopping policy, for every least-squares
//! problem of the crate that implements [`Problem`].
//!
//! A problem says how to evaluate its cost (the sum of its squared, weighted residuals), how to
//! linearise it at a state (J^T J and J^T r, or whatever reduced form it solves), how to solve
//! the damped normal equations
//!   (J^T J + lambda D) delta = -J^T r,   D = diag(J^T J), each entry at least `DIAGONAL_FLOOR`
//! (Marquardt 1963: the damping scales with each parameter's own curvature, so it does not
//! depend on the parameters' units), and how to move a state by a step on its parameters'
//! manifold (a rotation by a rotation vector, a homogeneous vector in its tangent space).
//! Structure stays with the problem: a dense one solves by Cholesky ([`solve_dense`]), one
//! with many small blocks (poses, points) eliminates them first (Schur complement) and solves
//! the reduced system by the dense Cholesky of [`cholesky`] or the block-sparse one of
//! [`sparse_cholesky`] (minimum-degree ordering of the block graph).
//!
//! The policy (Nielsen 1999's multiplicative schedule, as Ceres's and COLMAP's trust regions
//! behave): a step that lowers the cost is taken and lambda divided by `LAMBDA_DOWN`; one that
//! does not is refused and lambda multiplied by `LAMBDA_UP`; a singular system multiplies it by
//! `LAMBDA_SINGULAR`; lambda stays within [`Options::min_lambda`, `Options::max_lambda`]. An
//! iteration tries at most `Options::max_trials` steps. The solve stops when an accepted step
//! lowers the cost by less than `Options::function_tolerance` of it or is shorter than
//! `Options::step_tolerance`, when no step lowers it up to the largest damping (a minimum, to
//! the precision the cost can be evaluated), or at `Options::max_iterations`. A problem whose
//! every solve costs as much as a linearisation (the projective bundle adjustment's Schur
//! complement) counts refused steps as iterations (`Options::count_refused`), as Ceres does.

pub mod cholesky;
pub mod sparse_cholesky;

use nalgebra::{DMatrix, DVector};

/// Lambda is divided by this after an accepted step.
pub const LAMBDA_DOWN: f64 = 3.0;
/// Lambda is multiplied by this after a refused step.
pub const LAMBDA_UP: f64 = 4.0;
/// Lambda is multiplied by this when the damped system cannot be solved.
pub const LAMBDA_SINGULAR: f64 = 10.0;
/// Lambda's bounds: below the floor the damping is below rounding; above the ceiling no step
/// of any use is left.
pub const MIN_LAMBDA: f64 = 1e-12;
pub const MAX_LAMBDA: f64 = 1e12;
/// The smallest diagonal entry the damping scales (a parameter the data do not see yet).
pub const DIAGONAL_FLOOR: f64 = 1e-12;

/// A least-squares problem the driver can minimise.
pub trait Problem {
    /// The parameters.
    type State: Clone;
    /// A linearisation at a state (normal equations, or a reduced form of them).
    type Normal;
    /// A solution of the damped normal equations.
    type Step;
    /// The cost at `state`; not finite where it cannot be evaluated (such a state is refused).
    fn cost(&self, state: &Self::State) -> f64;
    /// The linearisation at `state`.
    fn linearise(&self, state: &Self::State) -> Self::Normal;
    /// The step of the normal equations damped by `lambda` (see the module docs), or `None`
    /// where they cannot be solved.
    fn solve(&self, normal: &Self::Normal, lambda: f64) -> Option<Self::Step>;
    /// `state` moved by `step`.
    fn apply(&self, state: &Self::State, step: &Self::Step) -> Self::State;
    /// The norm `Options::step_tolerance` is compared with (by default none: never small).
    fn step_norm(&self, _step: &Self::Step) -> f64 {
        f64::INFINITY
    }
}

/// When the driver stops, and the bounds of its damping.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Options {
    pub max_iterations: usize,
    /// Stop when an accepted step lowers the cost by less than this share of it.
    pub function_tolerance: f64,
    /// Stop when an accepted step's norm ([`Problem::step_norm`]) is below this (0: never).
    pub step_tolerance: f64,
    /// The damping the first iteration starts from.
    pub initial_lambda: f64,
    /// The damping never falls below this. A problem whose gauge the data leave free (a
    /// projective reconstruction's plane at infinity) keeps those directions out of its steps
    /// by this floor.
    pub min_lambda: f64,
    /// No step is tried at a damping above this: no step of any use is left.
    pub max_lambda: f64,
    /// Steps tried within one iteration before it gives up.
    pub max_trials: usize,
    /// A refused step counts as an iteration towards `max_iterations`, as Ceres counts its
    /// unsuccessful iterations: the cap then bounds the solves, not the linearisations. A
    /// problem whose solve costs as much as its linearisation (a bundle adjustment) sets it.
    pub count_refused: bool,
}

impl Default for Options {
    fn default() -> Self {
        Options {
            max_iterations: 50,
            function_tolerance: 1e-10,
            step_tolerance: 0.0,
            initial_lambda: 1e-3,
            min_lambda: MIN_LAMBDA,
            max_lambda: MAX_LAMBDA,
            max_trials: 12,
            count_refused: false,
        }
    }
}

impl Options {
    /// At most `max_iterations`, stopping at a relative decrease below `function_tolerance`,
    /// from the default damping.
    pub fn new(max_iterations: usize, function_tolerance: f64) -> Options {
        Options {
            max_iterations,
            function_tolerance,
            ..Options::default()
        }
    }
}

/// Why the driver stopped.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Termination {
    /// An accepted step lowered the cost by less than the tolerance.
    Converged,
    /// An accepted step was shorter than the step tolerance.
    SmallStep,
    /// No step of the last iteration lowered the cost.
    NoDecrease,
    /// The damped system could not be solved up to the largest damping.
    Singular,
    /// The iteration cap.
    IterationCap,
}

/// What a minimisation did.
#[derive(Debug, Clone, PartialEq)]
pub struct Report {
    pub initial_cost: f64,
    pub cost: f64,
    /// Iterations run: linearisations, and refused steps where `Options::count_refused`.
    pub iterations: usize,
    /// Steps accepted.
    pub accepted: usize,
    /// The damping after the last iteration (a following solve of the same problem can start
    /// from it).
    pub lambda: f64,
    pub termination: Termination,
}

/// What became of one tried step.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Outcome {
    /// It lowered the cost and was taken.
    Accepted,
    /// It did not lower the cost.
    Refused,
    /// The damped system could not be solved.
    Singular,
}

/// One tried step, as the observer of [`minimise`] sees it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Trial {
    /// The iteration it belongs to (from 1).
    pub iteration: usize,
    pub outcome: Outcome,
    /// The cost after it: the step's where accepted, the unchanged one otherwise.
    pub cost: f64,
    /// The damping after it.
    pub lambda: f64,
}

/// Minimises `problem` from `state` by the policy of the module docs; returns the final state,
/// the report and the last iteration's linearisation (at the state its accepted step left, or
/// at the solution where it accepted none: a covariance's). `observe` sees every tried step.
pub fn minimise<P: Problem>(
    problem: &P,
    state: P::State,
    o: &Options,
    observe: &mut dyn FnMut(&Trial),
) -> (P::State, Report, Option<P::Normal>) {
    let mut state = state;
    let mut cost = problem.cost(&state);
    let mut report = Report {
        initial_cost: cost,
        cost,
        iterations: 0,
        accepted: 0,
        lambda: o.initial_lambda,
        termination: Termination::IterationCap,
    };
    let mut lambda = o.initial_lambda;
    let mut last = None;
    'outer: while report.iterations < o.max_iterations {
        report.iterations += 1;
        // The previous linearisation is not held while the next one is formed.
        drop(last.take());
        let normal = problem.linearise(&state);
        let mut taken = None;
        let mut failure = Termination::NoDecrease;
        for _ in 0..o.max_trials {
            if lambda > o.max_lambda {
                break;
            }
            let iteration = report.iterations;
            let Some(step) = problem.solve(&normal, lambda) else {
                lambda *= LAMBDA_SINGULAR;
                failure = Termination::Singular;
                observe(&Trial {
                    iteration,
                    outcome: Outcome::Singular,
                    cost,
                    lambda,
                });
                continue;
            };
            let trial = problem.apply(&state, &step);
            let c = problem.cost(&trial);
            if c.is_finite() && c < cost {
                let decrease = (cost - c) / cost.max(f64::MIN_POSITIVE);
                taken = Some((decrease, problem.step_norm(&step)));
                state = trial;
                cost = c;
                lambda = (lambda / LAMBDA_DOWN).max(o.min_lambda);
                report.accepted += 1;
                observe(&Trial {
                    iteration,
                    outcome: Outcome::Accepted,
                    cost,
                    lambda,
                });
                break;
            }
            lambda *= LAMBDA_UP;
            failure = Termination::NoDecrease;
            observe(&Trial {
                iteration,
                outcome: Outcome::Refused,
                cost,
                lambda,
            });
            if o.count_refused && lambda <= o.max_lambda {
                report.iterations += 1;
                if report.iterations >= o.max_iterations {
                    last = Some(normal);
                    break 'outer;
                }
            }
        }
        last = Some(normal);
        match taken {
            None => {
                report.termination = failure;
                break;
            }
            Some((d, _)) if d < o.function_tolerance => {
                report.termination = Termination::Converged;
                break;
            }
            Some((_, s)) if s < o.step_tolerance => {
                report.termination = Termination::SmallStep;
                break;
            }
            Some(_) => {}
        }
    }
    report.cost = cost;
    report.lambda = lambda;
    (state, report, last)
}

/// Dense normal equations: J^T J and J^T r.
#[derive(Debug, Clone, PartialEq)]
pub struct DenseNormal {
    pub jtj: DMatrix<f64>,
    pub jtr: DVector<f64>,
}

impl DenseNormal {
    /// From the residuals `r` and their Jacobian `j` (rows: residuals).
    pub fn from_jacobian(j: &DMatrix<f64>, r: &DVector<f64>) -> DenseNormal {
        DenseNormal {
            jtj: j.transpose() * j,
            jtr: j.transpose() * r,
        }
    }
}

/// The damped step of dense normal equations, by Cholesky; `None` where the damped matrix is
/// not positive definite.
pub fn solve_dense(n: &DenseNormal, lambda: f64) -> Option<DVector<f64>> {
    let mut a = n.jtj.clone();
    for d in 0..a.nrows() {
        a[(d, d)] += lambda * n.jtj[(d, d)].max(DIAGONAL_FLOOR);
    }
    a.cholesky().map(|ch| -ch.solve(&n.jtr))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// y = a exp(b x) fitted to exact data, from a start far off.
    struct Exponential {
        x: Vec<f64>,
        y: Vec<f64>,
    }

    impl Exponential {
        fn residuals(&self, p: &[f64; 2]) -> DVector<f64> {
            DVector::from_iterator(
                self.x.len(),
                self.x
                    .iter()
                    .zip(&self.y)
                    .map(|(x, y)| p[0] * (p[1] * x).exp() - y),
            )
        }
    }

    impl Problem for Exponential {
        type State = [f64; 2];
        type Normal = DenseNormal;
        type Step = DVector<f64>;
        fn cost(&self, p: &[f64; 2]) -> f64 {
            self.residuals(p).norm_squared()
        }
        fn linearise(&self, p: &[f64; 2]) -> DenseNormal {
            let mut j = DMatrix::zeros(self.x.len(), 2);
            for (k, x) in self.x.iter().enumerate() {
                j[(k, 0)] = (p[1] * x).exp();
                j[(k, 1)] = p[0] * x * (p[1] * x).exp();
            }
            DenseNormal::from_jacobian(&j, &self.residuals(p))
        }
        fn solve(&self, n: &DenseNormal, lambda: f64) -> Option<DVector<f64>> {
            solve_dense(n, lambda)
        }
        fn apply(&self, p: &[f64; 2], s: &DVector<f64>) -> [f64; 2] {
            [p[0] + s[0], p[1] + s[1]]
        }
    }

    fn problem() -> Exponential {
        let x: Vec<f64> = (0..20).map(|k| k as f64 / 10.0).collect();
        let y = x.iter().map(|x| 2.5 * (-1.3 * x).exp()).collect();
        Exponential { x, y }
    }

    #[test]
    fn converges_to_the_exact_minimum_from_far() {
        let p = problem();
        let mut steps = 0;
        let (s, r, last) = minimise(&p, [1.0, 0.5], &Options::default(), &mut |t| {
            steps += usize::from(t.outcome == Outcome::Accepted)
        });
        assert!(
            (s[0] - 2.5).abs() < 1e-9 && (s[1] + 1.3).abs() < 1e-9,
            "{s:?}"
        );
        assert!(r.cost < 1e-20 && r.cost < r.initial_cost);
        assert_eq!(r.accepted, steps);
        assert!(r.iterations < 50, "{r:?}");
        assert!(last.is_some());
    }

    #[test]
    fn stops_at_the_iteration_cap_and_at_a_minimum() {
        let p = problem();
        let capped = Options {
            max_iterations: 2,
            ..Options::default()
        };
        let (_, r, _) = minimise(&p, [1.0, 0.5], &capped, &mut |_| {});
        assert_eq!(
            (r.iterations, r.termination),
            (2, Termination::IterationCap)
        );
        // At the minimum no step lowers the cost.
        let (_, r, _) = minimise(&p, [2.5, -1.3], &Options::default(), &mut |_| {});
        assert_eq!(r.termination, Termination::NoDecrease);
        assert_eq!(r.accepted, 0);
    }

    #[test]
    fn refused_steps_count_as_iterations_where_asked() {
        // From a start where the first steps at a tiny damping overshoot, the refused ones
        // count towards the cap only with `count_refused`.
        let p = problem();
        let mut events = Vec::new();
        let counted = Options {
            initial_lambda: 1e-12,
            count_refused: true,
            max_iterations: 50,
            max_trials: usize::MAX,
            ..Options::default()
        };
        let (_, r, _) = minimise(&p, [10.0, 2.0], &counted, &mut |t| events.push(*t));
        // Refused steps below the ceiling count; one that lifts the damping above it ends
        // the iteration instead.
        let refused = events
            .iter()
            .filter(|t| t.outcome == Outcome::Refused && t.lambda <= counted.max_lambda)
            .count();
        assert!(refused > 0, "{events:?}");
        // A linearisation per accepted step, and the last one where no step lowered the cost.
        let linearisations = r.accepted + usize::from(r.termination == Termination::NoDecrease);
        assert_eq!(r.iterations, linearisations + refused, "{r:?}");
        // Without it only the linearisations count: one per accepted step, and the last one
        // where it ended without a decrease.
        let plain = Options {
            count_refused: false,
            ..counted
        };
        let (_, q, _) = minimise(&p, [10.0, 2.0], &plain, &mut |_| {});
        let last = usize::from(q.termination == Termination::NoDecrease);
        assert_eq!(q.iterations, q.accepted + last, "{q:?}");
        assert!(q.iterations < r.iterations, "{q:?} {r:?}");
    }

    #[test]
    fn the_damping_keeps_its_floor_and_a_short_step_stops() {
        let p = problem();
        let floored = Options {
            min_lambda: 1e-2,
            initial_lambda: 1e-2,
            ..Options::default()
        };
        let mut lambdas = Vec::new();
        minimise(&p, [1.0, 0.5], &floored, &mut |t| lambdas.push(t.lambda));
        assert!(lambdas.iter().all(|&l| l >= 1e-2), "{lambdas:?}");
        // A step tolerance larger than any step stops after the first accepted one.
        let short = Options {
            step_tolerance: f64::INFINITY,
            ..Options::default()
        };
        struct Normed(Exponential);
        impl Problem for Normed {
            type State = [f64; 2];
            type Normal = DenseNormal;
            type Step = DVector<f64>;
            fn cost(&self, p: &[f64; 2]) -> f64 {
                self.0.cost(p)
            }
            fn linearise(&self, p: &[f64; 2]) -> DenseNormal {
                self.0.linearise(p)
            }
            fn solve(&self, n: &DenseNormal, lambda: f64) -> Option<DVector<f64>> {
                self.0.solve(n, lambda)
            }
            fn apply(&self, p: &[f64; 2], s: &DVector<f64>) -> [f64; 2] {
                self.0.apply(p, s)
            }
            fn step_norm(&self, s: &DVector<f64>) -> f64 {
                s.norm()
            }
        }
        let (_, r, _) = minimise(&Normed(problem()), [1.0, 0.5], &short, &mut |_| {});
        assert_eq!((r.accepted, r.termination), (1, Termination::SmallStep));
        // Without a step norm the tolerance never stops it.
        let (_, r, _) = minimise(&p, [1.0, 0.5], &short, &mut |_| {});
        assert_ne!(r.termination, Termination::SmallStep);
    }

    #[test]
    fn a_singular_system_raises_the_damping_until_it_solves() {
        // Both parameters see the same data at x = 0 only: J^T J is singular, the damped one
        // is not (the floor of its diagonal).
        let p = Exponential {
            x: vec![0.0; 5],
            y: vec![3.0; 5],
        };
        let (s, r, _) = minimise(&p, [1.0, 0.0], &Options::default(), &mut |_| {});
        assert!((s[0] - 3.0).abs() < 1e-6, "{s:?} {r:?}");
    }
}

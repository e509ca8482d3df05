//! A small Levenberg-Marquardt solver for block-structured least squares.
//!
//! The residual vector is a concatenation of blocks; each block depends on a few
//! parameters (a camera's intrinsics, one view's pose, ...). The Jacobian is taken by
//! central differences block by block and accumulated straight into the normal
//! equations, so the cost grows with the number of blocks, not with their product.

use nalgebra::{DMatrix, DVector};

/// One block of residuals and the parameters it depends on.
#[derive(Clone, Debug)]
pub struct Block {
    pub params: Vec<usize>,
    pub len: usize,
}

/// A least-squares problem `min sum_b |r_b(p)|^2`.
pub trait Problem {
    fn n_params(&self) -> usize;
    fn blocks(&self) -> &[Block];
    /// Writes block `b`'s residuals for parameters `p` into `out` (`len` values).
    fn eval(&self, b: usize, p: &[f64], out: &mut [f64]);
}

#[derive(Clone, Debug)]
pub struct LmOptions {
    pub max_iterations: usize,
    /// Stop when the relative cost decrease of an accepted step is below this.
    pub cost_tolerance: f64,
}

impl Default for LmOptions {
    fn default() -> Self {
        LmOptions {
            max_iterations: 200,
            cost_tolerance: 1e-12,
        }
    }
}

#[derive(Clone, Debug)]
pub struct LmReport {
    pub iterations: usize,
    pub initial_cost: f64,
    /// Sum of squared residuals at the solution.
    pub cost: f64,
    pub converged: bool,
    /// Standard deviations of the free parameters (sigma from the residuals), by parameter
    /// index; 0 for fixed parameters and NaN where the normal matrix is singular.
    pub std_dev: Vec<f64>,
}

/// Total cost and residual count.
pub fn cost(prob: &impl Problem, p: &[f64]) -> (f64, usize) {
    let mut buf = Vec::new();
    let mut c = 0.0;
    let mut n = 0;
    for (b, blk) in prob.blocks().iter().enumerate() {
        buf.resize(blk.len, 0.0);
        prob.eval(b, p, &mut buf);
        c += buf.iter().map(|r| r * r).sum::<f64>();
        n += blk.len;
    }
    (c, n)
}

fn normal_equations(
    prob: &impl Problem,
    p: &[f64],
    index: &[Option<usize>],
    nf: usize,
) -> (DMatrix<f64>, DVector<f64>) {
    let mut jtj = DMatrix::<f64>::zeros(nf, nf);
    let mut jtr = DVector::<f64>::zeros(nf);
    let mut q = p.to_vec();
    let mut r0 = Vec::new();
    let (mut rp, mut rm) = (Vec::new(), Vec::new());
    for (b, blk) in prob.blocks().iter().enumerate() {
        r0.resize(blk.len, 0.0);
        rp.resize(blk.len, 0.0);
        rm.resize(blk.len, 0.0);
        prob.eval(b, p, &mut r0);
        let free: Vec<(usize, usize)> = blk.params.iter().filter_map(|&k| index[k].map(|f| (k, f))).collect();
        let mut cols: Vec<Vec<f64>> = Vec::with_capacity(free.len());
        for &(k, _) in &free {
            let h = 1e-6 * (1.0 + p[k].abs());
            q[k] = p[k] + h;
            prob.eval(b, &q, &mut rp);
            q[k] = p[k] - h;
            prob.eval(b, &q, &mut rm);
            q[k] = p[k];
            cols.push(rp.iter().zip(&rm).map(|(a, b)| (a - b) / (2.0 * h)).collect());
        }
        for (a, &(_, fa)) in free.iter().enumerate() {
            jtr[fa] += cols[a].iter().zip(&r0).map(|(j, r)| j * r).sum::<f64>();
            for (c, &(_, fc)) in free.iter().enumerate().skip(a) {
                let v: f64 = cols[a].iter().zip(&cols[c]).map(|(x, y)| x * y).sum();
                jtj[(fa, fc)] += v;
                if fa != fc {
                    jtj[(fc, fa)] += v;
                }
            }
        }
    }
    (jtj, jtr)
}

/// Minimises the problem over the parameters with `free[k]`, starting from `p` (updated).
pub fn solve(prob: &impl Problem, p: &mut [f64], free: &[bool], opt: &LmOptions) -> LmReport {
    assert_eq!(p.len(), prob.n_params());
    assert_eq!(free.len(), p.len());
    let mut index = vec![None; p.len()];
    let mut nf = 0;
    for (k, &f) in free.iter().enumerate() {
        if f {
            index[k] = Some(nf);
            nf += 1;
        }
    }
    let (mut c, n_res) = cost(prob, p);
    let initial_cost = c;
    let mut lambda = 1e-3;
    let mut converged = false;
    let mut iterations = 0;
    let mut trial = p.to_vec();
    'outer: while iterations < opt.max_iterations {
        iterations += 1;
        let (jtj, jtr) = normal_equations(prob, p, &index, nf);
        loop {
            let mut a = jtj.clone();
            for i in 0..nf {
                a[(i, i)] += lambda * jtj[(i, i)].max(1e-12);
            }
            let step = a.cholesky().map(|ch| ch.solve(&(-&jtr)));
            let Some(step) = step else {
                lambda *= 10.0;
                if lambda > 1e16 {
                    break 'outer;
                }
                continue;
            };
            trial.copy_from_slice(p);
            for (k, ix) in index.iter().enumerate() {
                if let Some(f) = ix {
                    trial[k] += step[*f];
                }
            }
            let (ct, _) = cost(prob, &trial);
            if ct.is_finite() && ct <= c {
                let rel = (c - ct) / c.max(1e-300);
                p.copy_from_slice(&trial);
                c = ct;
                lambda = (lambda / 3.0).max(1e-12);
                if rel < opt.cost_tolerance {
                    converged = true;
                    break 'outer;
                }
                break;
            }
            lambda *= 4.0;
            if lambda > 1e16 {
                converged = true;
                break 'outer;
            }
        }
    }
    // Parameter uncertainty from the Gauss-Newton normal matrix at the solution.
    let (jtj, _) = normal_equations(prob, p, &index, nf);
    let dof = n_res.saturating_sub(nf).max(1) as f64;
    let s2 = c / dof;
    let inv = jtj.try_inverse();
    let std_dev = index
        .iter()
        .map(|ix| match (ix, &inv) {
            (None, _) => 0.0,
            (Some(f), Some(m)) => (m[(*f, *f)] * s2).max(0.0).sqrt(),
            (Some(_), None) => f64::NAN,
        })
        .collect();
    LmReport {
        iterations,
        initial_cost,
        cost: c,
        converged,
        std_dev,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Fit y = a exp(b x) + c.
    struct Exp {
        xs: Vec<f64>,
        ys: Vec<f64>,
        blocks: Vec<Block>,
    }
    impl Problem for Exp {
        fn n_params(&self) -> usize {
            3
        }
        fn blocks(&self) -> &[Block] {
            &self.blocks
        }
        fn eval(&self, b: usize, p: &[f64], out: &mut [f64]) {
            out[0] = p[0] * (p[1] * self.xs[b]).exp() + p[2] - self.ys[b];
        }
    }

    #[test]
    fn fits_a_curve_and_respects_fixed_parameters() {
        let xs: Vec<f64> = (0..30).map(|i| i as f64 * 0.1).collect();
        let ys = xs.iter().map(|x| 2.0 * (-1.3 * x).exp() + 0.5).collect();
        let blocks = (0..30)
            .map(|_| Block {
                params: vec![0, 1, 2],
                len: 1,
            })
            .collect();
        let prob = Exp { xs, ys, blocks };
        let mut p = [1.0, -0.5, 0.0];
        let r = solve(&prob, &mut p, &[true; 3], &LmOptions::default());
        assert!(r.cost < 1e-18, "{r:?}");
        assert!((p[0] - 2.0).abs() < 1e-6 && (p[1] + 1.3).abs() < 1e-6 && (p[2] - 0.5).abs() < 1e-6);
        let mut p = [1.0, -0.5, 0.7];
        solve(&prob, &mut p, &[true, true, false], &LmOptions::default());
        assert_eq!(p[2], 0.7);
    }
}

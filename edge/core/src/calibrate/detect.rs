//! Checkerboard detection: saddle-point candidates, lattice growth, ordering, sub-pixel refinement.
//!
//! 1. The image is reduced by 2x box steps until its longer side is at most
//!    [`DetectOptions::max_working_size`]; candidates and the grid are found there.
//! 2. Candidates: local maxima of the scale-normalised saddle strength
//!    `sigma^2 sqrt(max(0, Ixy^2 - Ixx Iyy))` of the Gaussian-smoothed image (an X-junction
//!    is a saddle: curvatures of opposite sign), tried at a few scales.
//! 3. A lattice is grown from seed candidates: each step predicts the next corner by linear
//!    extrapolation (or a parallelogram) of already accepted ones and accepts the nearest
//!    candidate that is an X-junction (four alternating sectors on a circle around it) with
//!    the opposite polarity (its Hessian's bright axis turned by about 90 degrees).
//! 4. The grid must be a full `cols x rows` rectangle; it is then ordered (see the module
//!    convention in [`super`]) and refined at full resolution by OpenCV's `cornerSubPix`
//!    iteration (each gradient is orthogonal to the vector from the corner to its pixel).

use std::collections::HashMap;

use nalgebra::{Matrix2, SymmetricEigen, Vector2};

use super::Board;
use crate::image::Plane;

/// Detection settings.
#[derive(Clone, Debug)]
pub struct DetectOptions {
    /// Longest side of the working image used to find the grid (refinement is at full size).
    pub max_working_size: usize,
    /// Gaussian scales (working-image pixels) tried in order for the saddle response.
    pub sigmas: Vec<f32>,
    /// Largest half-window of the sub-pixel refinement (OpenCV's sample uses 11: winSize
    /// (11, 11), a 23x23 window); the half-window is also limited to 0.32 of the local
    /// corner spacing (larger windows were pulled 1-1.5 px on foreshortened views of the
    /// OpenCV sample, as OpenCV's (11, 11) is; README.md, Calibration).
    pub max_half_window: usize,
    /// Sub-pixel iterations and the stop threshold on the update (pixels).
    pub subpix_iterations: usize,
    pub subpix_eps: f64,
}

impl Default for DetectOptions {
    fn default() -> Self {
        DetectOptions {
            max_working_size: 1400,
            sigmas: vec![1.5, 2.5, 1.0, 4.0],
            max_half_window: 11,
            subpix_iterations: 30,
            subpix_eps: 0.01,
        }
    }
}

/// A found board: corners in the documented order, full-resolution pixel coordinates.
#[derive(Clone, Debug)]
pub struct Detection {
    pub corners: Vec<Vector2<f64>>,
    pub cols: usize,
    pub rows: usize,
}

/// Why an image gave no board.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum Rejection {
    #[error("no checkerboard found ({candidates} corner candidates, no lattice of at least 2x2)")]
    NotFound { candidates: usize },
    #[error("found a {found_cols}x{found_rows} corner grid, expected {cols}x{rows} (wrong board size?)")]
    WrongCount {
        found_cols: usize,
        found_rows: usize,
        cols: usize,
        rows: usize,
    },
    #[error(
        "partial board: {found} of {expected} corners in a {found_cols}x{found_rows} grid \
         (board cut by the image border, occluded or unevenly lit?)"
    )]
    Partial {
        found: usize,
        expected: usize,
        found_cols: usize,
        found_rows: usize,
    },
    #[error("image too small ({width}x{height})")]
    TooSmall { width: usize, height: usize },
}

/// Finds `board` in `img`; corners are refined to sub-pixel accuracy.
pub fn detect(img: &Plane, board: &Board, opt: &DetectOptions) -> Result<Detection, Rejection> {
    if img.width < 16 || img.height < 16 {
        return Err(Rejection::TooSmall {
            width: img.width,
            height: img.height,
        });
    }
    // Working pyramid level.
    let mut work = img.clone();
    let mut factor = 1usize;
    while work.width.max(work.height) > opt.max_working_size && work.width >= 32 && work.height >= 32 {
        work = half(&work);
        factor *= 2;
    }
    let mut best: Option<Rejection> = None;
    for &sigma in &opt.sigmas {
        match find_grid(&work, board, sigma) {
            Ok(grid) => {
                let mut corners: Vec<Vector2<f64>> = grid
                    .iter()
                    .map(|p| p * factor as f64 + Vector2::repeat((factor as f64 - 1.0) / 2.0))
                    .collect();
                refine(img, board, &mut corners, opt);
                return Ok(Detection {
                    corners,
                    cols: board.cols,
                    rows: board.rows,
                });
            }
            Err(r) => {
                if rank(&r) > best.as_ref().map_or(-1, rank) {
                    best = Some(r);
                }
            }
        }
    }
    Err(best.unwrap_or(Rejection::NotFound { candidates: 0 }))
}

/// How informative a rejection is (the most informative one over the scales is reported).
fn rank(r: &Rejection) -> i64 {
    match r {
        Rejection::TooSmall { .. } => 0,
        Rejection::NotFound { candidates } => (*candidates as i64).min(1000),
        Rejection::Partial { found, .. } => 1_000_000 + *found as i64,
        Rejection::WrongCount { .. } => 10_000_000,
    }
}

/// 2x box reduction (output pixel `x` covers input pixels `2x, 2x+1`).
fn half(p: &Plane) -> Plane {
    let (w, h) = (p.width / 2, p.height / 2);
    let mut out = Plane::new(w, h);
    for y in 0..h {
        for x in 0..w {
            let i = 2 * y * p.width + 2 * x;
            out.data[y * w + x] = 0.25 * (p.data[i] + p.data[i + 1] + p.data[i + p.width] + p.data[i + p.width + 1]);
        }
    }
    out
}

/// Separable Gaussian blur with clamped borders.
pub fn gaussian(p: &Plane, sigma: f32) -> Plane {
    if sigma <= 0.0 {
        return p.clone();
    }
    let r = (3.0 * sigma).ceil() as isize;
    let k: Vec<f32> = (-r..=r)
        .map(|i| (-(i * i) as f32 / (2.0 * sigma * sigma)).exp())
        .collect();
    let s: f32 = k.iter().sum();
    let k: Vec<f32> = k.iter().map(|v| v / s).collect();
    let (w, h) = (p.width as isize, p.height as isize);
    let mut tmp = Plane::new(p.width, p.height);
    for y in 0..h {
        let row = &p.data[(y * w) as usize..((y + 1) * w) as usize];
        for x in 0..w {
            let mut acc = 0.0;
            for (j, kv) in k.iter().enumerate() {
                let xx = (x + j as isize - r).clamp(0, w - 1);
                acc += kv * row[xx as usize];
            }
            tmp.data[(y * w + x) as usize] = acc;
        }
    }
    let mut out = Plane::new(p.width, p.height);
    for y in 0..h {
        for x in 0..w {
            let mut acc = 0.0;
            for (j, kv) in k.iter().enumerate() {
                let yy = (y + j as isize - r).clamp(0, h - 1);
                acc += kv * tmp.data[(yy * w + x) as usize];
            }
            out.data[(y * w + x) as usize] = acc;
        }
    }
    out
}

/// A corner candidate on the working image.
#[derive(Clone, Debug)]
struct Candidate {
    p: Vector2<f64>,
    /// Unit eigenvector of the Hessian with positive curvature (towards the bright sectors).
    bright_axis: Vector2<f64>,
}

fn candidates(work: &Plane, sigma: f32, expected: usize) -> (Vec<Candidate>, Plane) {
    let g = gaussian(work, sigma);
    let (w, h) = (g.width, g.height);
    let mut resp = vec![0f32; w * h];
    let mut hess = vec![[0f32; 3]; w * h];
    let s2 = sigma * sigma;
    for y in 1..h - 1 {
        for x in 1..w - 1 {
            let i = y * w + x;
            let c = g.data[i];
            let ixx = g.data[i + 1] - 2.0 * c + g.data[i - 1];
            let iyy = g.data[i + w] - 2.0 * c + g.data[i - w];
            let ixy = 0.25 * (g.data[i + w + 1] - g.data[i + w - 1] - g.data[i - w + 1] + g.data[i - w - 1]);
            let d = ixy * ixy - ixx * iyy;
            resp[i] = if d > 0.0 { s2 * d.sqrt() } else { 0.0 };
            hess[i] = [ixx, ixy, iyy];
        }
    }
    let nms = (1.5 * sigma).round().max(2.0) as isize;
    let border = (nms as usize).max(3);
    let mut peaks: Vec<(usize, usize, f32)> = Vec::new();
    for y in border..h.saturating_sub(border) {
        'px: for x in border..w.saturating_sub(border) {
            let v = resp[y * w + x];
            if v <= 0.0 {
                continue;
            }
            for dy in -nms..=nms {
                for dx in -nms..=nms {
                    if dx == 0 && dy == 0 {
                        continue;
                    }
                    let j = (y as isize + dy) as usize * w + (x as isize + dx) as usize;
                    let u = resp[j];
                    // Ties broken by index so plateaus give one peak.
                    if u > v || (u == v && j < y * w + x) {
                        continue 'px;
                    }
                }
            }
            peaks.push((x, y, v));
        }
    }
    peaks.sort_by(|a, b| b.2.total_cmp(&a.2));
    if peaks.is_empty() {
        return (Vec::new(), g);
    }
    // Threshold relative to the typical strength of the strongest `expected` peaks.
    let k = (expected / 2).min(peaks.len() - 1);
    let thr = 0.15 * peaks[k].2;
    let keep = (3 * expected + 64).min(peaks.len());
    let c = peaks[..keep]
        .iter()
        .filter(|p| p.2 >= thr)
        .map(|&(x, y, _)| {
            let [a, b, c] = hess[y * w + x];
            let e = SymmetricEigen::new(Matrix2::new(a as f64, b as f64, b as f64, c as f64));
            let i = if e.eigenvalues[0] > e.eigenvalues[1] { 0 } else { 1 };
            let ax = e.eigenvectors.column(i).into_owned();
            Candidate {
                p: Vector2::new(x as f64, y as f64),
                bright_axis: ax.normalize(),
            }
        })
        .collect();
    (c, g)
}

/// True if a circle of radius `r` around `p` crosses four alternating sectors, opposite
/// sectors alike (an X-junction, not an L corner, an edge or a blob).
fn is_x_junction(g: &Plane, p: Vector2<f64>, r: f64) -> bool {
    const N: usize = 32;
    let mut s = [0f32; N];
    for (k, v) in s.iter_mut().enumerate() {
        let a = k as f64 * std::f64::consts::TAU / N as f64;
        match g.sample(p.x + r * a.cos(), p.y + r * a.sin()) {
            Some(x) => *v = x,
            None => return false,
        }
    }
    let (lo, hi) = s.iter().fold((f32::MAX, f32::MIN), |(l, h), &v| (l.min(v), h.max(v)));
    if hi - lo <= 1e-6 {
        return false;
    }
    let mid = 0.5 * (lo + hi);
    let b: Vec<bool> = s.iter().map(|&v| v > mid).collect();
    let changes = (0..N).filter(|&k| b[k] != b[(k + 1) % N]).count();
    let opposite = (0..N / 2).filter(|&k| b[k] == b[k + N / 2]).count();
    changes == 4 && opposite * 10 >= (N / 2) * 8
}

type Cell = (i32, i32);

/// Grows a lattice from candidate `seed`; returns cell -> candidate index.
fn grow(cands: &[Candidate], g: &Plane, seed: usize) -> HashMap<Cell, usize> {
    let mut grid: HashMap<Cell, usize> = HashMap::new();
    let s = &cands[seed];
    // Nearest candidates as possible first steps.
    let mut near: Vec<(f64, usize)> = cands
        .iter()
        .enumerate()
        .filter(|(i, _)| *i != seed)
        .map(|(i, c)| ((c.p - s.p).norm_squared(), i))
        .collect();
    near.sort_by(|a, b| a.0.total_cmp(&b.0));
    let opposite = |a: &Candidate, b: &Candidate| a.bright_axis.dot(&b.bright_axis).abs() < 0.5;
    let near: Vec<usize> = near
        .iter()
        .take(8)
        .map(|n| n.1)
        .filter(|&i| opposite(&cands[i], s))
        .collect();
    let Some(&n1) = near.first() else {
        return grid;
    };
    let u = cands[n1].p - s.p;
    if !is_x_junction(g, s.p, 0.3 * u.norm()) {
        return grid;
    }
    // Second step: a near candidate far from the u line, of comparable distance.
    let Some(&n2) = near.iter().skip(1).find(|&&i| {
        let v = cands[i].p - s.p;
        let cos = (u.dot(&v) / (u.norm() * v.norm())).abs();
        cos < 0.6 && v.norm() < 3.0 * u.norm() && u.norm() < 3.0 * v.norm()
    }) else {
        return grid;
    };
    let v = cands[n2].p - s.p;
    grid.insert((0, 0), seed);
    let mut used = vec![false; cands.len()];
    used[seed] = true;
    let pos = |grid: &HashMap<Cell, usize>, c: Cell| grid.get(&c).map(|&i| cands[i].p);
    let mut changed = true;
    while changed {
        changed = false;
        let mut cells: Vec<Cell> = grid.keys().copied().collect();
        cells.sort();
        for c in cells {
            let pc = pos(&grid, c).unwrap();
            for d in [(1, 0), (-1, 0), (0, 1), (0, -1)] {
                let t = (c.0 + d.0, c.1 + d.1);
                if grid.contains_key(&t) {
                    continue;
                }
                let back = (c.0 - d.0, c.1 - d.1);
                let pred = if let Some(pb) = pos(&grid, back) {
                    2.0 * pc - pb
                } else {
                    let perp = [(d.1, d.0), (-d.1, -d.0)];
                    let para = perp.iter().find_map(|e| {
                        let a = pos(&grid, (t.0 + e.0, t.1 + e.1))?;
                        let b = pos(&grid, (c.0 + e.0, c.1 + e.1))?;
                        Some(pc + a - b)
                    });
                    match para {
                        Some(p) => p,
                        None if grid.len() <= 2 || c == (0, 0) => pc + u * d.0 as f64 + v * d.1 as f64,
                        None => continue,
                    }
                };
                let step = (pred - pc).norm();
                if step < 2.0 {
                    continue;
                }
                let radius2 = (0.35 * step).powi(2);
                let mut best: Option<(f64, usize)> = None;
                for (i, cand) in cands.iter().enumerate() {
                    if used[i] {
                        continue;
                    }
                    let d2 = (cand.p - pred).norm_squared();
                    if d2 < radius2 && best.is_none_or(|b| d2 < b.0) {
                        best = Some((d2, i));
                    }
                }
                let Some((_, i)) = best else { continue };
                let here = &cands[grid[&c]];
                if !opposite(here, &cands[i]) || !is_x_junction(g, cands[i].p, 0.3 * step) {
                    continue;
                }
                used[i] = true;
                grid.insert(t, i);
                changed = true;
            }
        }
    }
    grid
}

/// Finds the board's corners on the working image, ordered; integer-pixel accuracy.
fn find_grid(work: &Plane, board: &Board, sigma: f32) -> Result<Vec<Vector2<f64>>, Rejection> {
    let (cands, g) = candidates(work, sigma, board.len());
    let n_cands = cands.len();
    if n_cands < 4 {
        return Err(Rejection::NotFound { candidates: n_cands });
    }
    // Seeds: the strongest candidates, then those nearest the candidates' median.
    let mut xs: Vec<f64> = cands.iter().map(|c| c.p.x).collect();
    let mut ys: Vec<f64> = cands.iter().map(|c| c.p.y).collect();
    xs.sort_by(f64::total_cmp);
    ys.sort_by(f64::total_cmp);
    let med = Vector2::new(xs[xs.len() / 2], ys[ys.len() / 2]);
    let mut by_centre: Vec<usize> = (0..n_cands).collect();
    by_centre.sort_by(|&a, &b| {
        (cands[a].p - med)
            .norm_squared()
            .total_cmp(&(cands[b].p - med).norm_squared())
    });
    let mut seeds: Vec<usize> = Vec::new();
    for i in by_centre.into_iter().take(6).chain(0..n_cands.min(6)) {
        if !seeds.contains(&i) {
            seeds.push(i);
        }
    }
    let mut best: Option<HashMap<Cell, usize>> = None;
    for &seed in &seeds {
        let grid = grow(&cands, &g, seed);
        if grid.len() > best.as_ref().map_or(0, |b| b.len()) {
            let full = grid.len() == board.len();
            best = Some(grid);
            if full {
                break;
            }
        }
    }
    let grid = match best {
        Some(g) if g.len() >= 4 => g,
        _ => return Err(Rejection::NotFound { candidates: n_cands }),
    };
    let (i0, i1) = grid
        .keys()
        .fold((i32::MAX, i32::MIN), |(a, b), c| (a.min(c.0), b.max(c.0)));
    let (j0, j1) = grid
        .keys()
        .fold((i32::MAX, i32::MIN), |(a, b), c| (a.min(c.1), b.max(c.1)));
    let (ni, nj) = ((i1 - i0 + 1) as usize, (j1 - j0 + 1) as usize);
    let (fc, fr) = (ni.max(nj), ni.min(nj));
    let complete = grid.len() == ni * nj;
    if complete && (fc > board.cols || fr > board.rows) {
        return Err(Rejection::WrongCount {
            found_cols: fc,
            found_rows: fr,
            cols: board.cols,
            rows: board.rows,
        });
    }
    if !complete || fc != board.cols || fr != board.rows {
        return Err(Rejection::Partial {
            found: grid.len(),
            expected: board.len(),
            found_cols: fc,
            found_rows: fr,
        });
    }
    let at = |i: usize, j: usize| cands[grid[&(i0 + i as i32, j0 + j as i32)]].p;
    Ok(order(ni, nj, at, board))
}

/// Orders a complete `ni x nj` lattice (`at(i, j)`) by the module convention.
fn order(ni: usize, nj: usize, at: impl Fn(usize, usize) -> Vector2<f64>, board: &Board) -> Vec<Vector2<f64>> {
    // Candidate orderings: (transpose, flip_a, flip_b) such that rows have `cols` entries.
    let mut best: Option<(f64, f64, Vec<Vector2<f64>>)> = None;
    for transpose in [false, true] {
        let (na, nb) = if transpose { (nj, ni) } else { (ni, nj) };
        if na != board.cols || nb != board.rows {
            continue;
        }
        for fa in [false, true] {
            for fb in [false, true] {
                let pts: Vec<Vector2<f64>> = (0..nb)
                    .flat_map(|b| (0..na).map(move |a| (a, b)))
                    .map(|(a, b)| {
                        let a = if fa { na - 1 - a } else { a };
                        let b = if fb { nb - 1 - b } else { b };
                        if transpose {
                            at(b, a)
                        } else {
                            at(a, b)
                        }
                    })
                    .collect();
                let d0 = pts[0].norm_squared();
                let dir = pts[1] - pts[0];
                let horiz = -(dir.x.abs() / dir.norm().max(1e-9));
                let better = match &best {
                    None => true,
                    Some((bd, bh, _)) => d0 < bd - 1e-6 || ((d0 - bd).abs() <= 1e-6 && horiz < *bh),
                };
                if better {
                    best = Some((d0, horiz, pts));
                }
            }
        }
    }
    best.expect("a complete grid of the board's size has an ordering").2
}

/// Local corner spacing for each corner (distance to its nearest grid neighbour).
fn spacing(board: &Board, c: &[Vector2<f64>], k: usize) -> f64 {
    let (i, j) = ((k % board.cols) as isize, (k / board.cols) as isize);
    let mut s = f64::MAX;
    for (di, dj) in [(1, 0), (-1, 0), (0, 1), (0, -1)] {
        let (a, b) = (i + di, j + dj);
        if a >= 0 && b >= 0 && (a as usize) < board.cols && (b as usize) < board.rows {
            s = s.min((c[b as usize * board.cols + a as usize] - c[k]).norm());
        }
    }
    s
}

/// Sub-pixel refinement of all corners in place (full-resolution image).
fn refine(img: &Plane, board: &Board, corners: &mut [Vector2<f64>], opt: &DetectOptions) {
    let init = corners.to_vec();
    for k in 0..corners.len() {
        let half = ((0.32 * spacing(board, &init, k)).round() as usize).clamp(2, opt.max_half_window.max(2));
        corners[k] = corner_subpix(img, init[k], half, opt.subpix_iterations, opt.subpix_eps);
    }
}

/// Sub-pixel corner refinement in the manner of OpenCV's `cornerSubPix`: every image
/// gradient `g` at pixel `p` near the corner is orthogonal to `p - q`, so
/// `q = (sum w g g^T)^-1 sum w g g^T p` over a `(2 half + 1)^2` window with Gaussian
/// weights (sigma = half / sqrt 2) centred on the current `q`, iterated. Unlike OpenCV the
/// gradients are taken at whole pixels (no bilinear resampling of the patch), which
/// removes a bias of up to 0.08 px on sharp edges. A point that runs more than `half`
/// from its start keeps its start.
pub fn corner_subpix(img: &Plane, start: Vector2<f64>, half: usize, iterations: usize, eps: f64) -> Vector2<f64> {
    let (w, hgt) = (img.width as isize, img.height as isize);
    let h = half as isize;
    let inv_h2 = 1.0 / (half as f64 * half as f64);
    let at = |x: isize, y: isize| img.data[(y.clamp(0, hgt - 1) * w + x.clamp(0, w - 1)) as usize] as f64;
    let mut q = start;
    for _ in 0..iterations.max(1) {
        let (cx, cy) = (q.x.round() as isize, q.y.round() as isize);
        let (mut a, mut b, mut c, mut bb1, mut bb2) = (0.0, 0.0, 0.0, 0.0, 0.0);
        for y in cy - h..=cy + h {
            for x in cx - h..=cx + h {
                let gx = 0.5 * (at(x + 1, y) - at(x - 1, y));
                let gy = 0.5 * (at(x, y + 1) - at(x, y - 1));
                let (px, py) = (x as f64 - q.x, y as f64 - q.y);
                let wt = (-(px * px + py * py) * inv_h2).exp();
                let (gxx, gxy, gyy) = (gx * gx * wt, gx * gy * wt, gy * gy * wt);
                a += gxx;
                b += gxy;
                c += gyy;
                bb1 += gxx * px + gxy * py;
                bb2 += gxy * px + gyy * py;
            }
        }
        let det = a * c - b * b;
        if det.abs() <= 1e-12 * (a * c).abs().max(1e-300) {
            break;
        }
        let dx = (c * bb1 - b * bb2) / det;
        let dy = (a * bb2 - b * bb1) / det;
        q += Vector2::new(dx, dy);
        if dx * dx + dy * dy < eps * eps {
            break;
        }
    }
    let d = q - start;
    if d.x.abs() > half as f64 || d.y.abs() > half as f64 || !q.x.is_finite() || !q.y.is_finite() {
        start
    } else {
        q
    }
}

#[cfg(test)]
mod tests {
    use super::super::testdata;
    use super::*;

    /// A synthetic board image rendered by supersampling a homography.
    fn synthetic(board: &Board, w: usize, h: usize, hom: nalgebra::Matrix3<f64>) -> Plane {
        let inv = hom.try_inverse().unwrap();
        let mut p = Plane::new(w, h);
        let ss = 8;
        for y in 0..h {
            for x in 0..w {
                let mut acc = 0.0;
                for sy in 0..ss {
                    for sx in 0..ss {
                        let u = x as f64 + (sx as f64 + 0.5) / ss as f64 - 0.5;
                        let v = y as f64 + (sy as f64 + 0.5) / ss as f64 - 0.5;
                        let b = inv * nalgebra::Vector3::new(u, v, 1.0);
                        let (bx, by) = (b.x / b.z, b.y / b.z);
                        // Squares of unit size; inner corners at integer (1..=cols, 1..=rows).
                        let inside =
                            bx >= 0.0 && by >= 0.0 && bx <= (board.cols + 1) as f64 && by <= (board.rows + 1) as f64;
                        let dark = inside && ((bx.floor() as i64 + by.floor() as i64) % 2 == 0);
                        acc += if dark { 30.0 } else { 220.0 };
                    }
                }
                p.data[y * w + x] = acc / (ss * ss) as f32;
            }
        }
        p
    }

    #[test]
    fn synthetic_board_is_found_ordered_and_subpixel_accurate() {
        let board = Board::new(7, 5, 1.0);
        let hom = nalgebra::Matrix3::new(31.0, 4.0, 60.3, -3.0, 29.0, 50.7, 0.0002, 0.0003, 1.0);
        let img = synthetic(&board, 400, 300, hom);
        let d = detect(&img, &board, &DetectOptions::default()).unwrap();
        assert_eq!(d.corners.len(), 35);
        let mut worst: f64 = 0.0;
        for (k, c) in d.corners.iter().enumerate() {
            let (i, j) = ((k % 7) as f64 + 1.0, (k / 7) as f64 + 1.0);
            let t = hom * nalgebra::Vector3::new(i, j, 1.0);
            let e = Vector2::new(t.x / t.z, t.y / t.z) - c;
            worst = worst.max(e.norm());
        }
        assert!(worst < 0.05, "worst corner error {worst} px");
        // Wrong size asked: a partial or wrong-count rejection, not a bogus board.
        let err = detect(&img, &Board::new(8, 5, 1.0), &DetectOptions::default()).unwrap_err();
        assert!(matches!(err, Rejection::Partial { .. }), "{err}");
        let err = detect(&img, &Board::new(6, 5, 1.0), &DetectOptions::default()).unwrap_err();
        assert!(matches!(err, Rejection::WrongCount { .. }), "{err}");
        let blank = Plane::filled(200, 100, 7.0);
        assert!(matches!(
            detect(&blank, &board, &DetectOptions::default()).unwrap_err(),
            Rejection::NotFound { .. }
        ));
    }

    fn worst_error(d: &Detection, board: &Board, hom: &nalgebra::Matrix3<f64>) -> f64 {
        let mut worst: f64 = 0.0;
        for (k, c) in d.corners.iter().enumerate() {
            let (i, j) = ((k % board.cols) as f64 + 1.0, (k / board.cols) as f64 + 1.0);
            let t = hom * nalgebra::Vector3::new(i, j, 1.0);
            worst = worst.max((Vector2::new(t.x / t.z, t.y / t.z) - c).norm());
        }
        worst
    }

    /// Defocus, uneven light with vignetting and noise, and a board the image cuts: the corners
    /// stay sub-pixel where the board is whole, and a cut board is rejected with its reason.
    #[test]
    fn blur_uneven_light_and_cut_boards() {
        let board = Board::new(7, 5, 1.0);
        let hom = nalgebra::Matrix3::new(31.0, 4.0, 60.3, -3.0, 29.0, 50.7, 0.0002, 0.0003, 1.0);
        let sharp = synthetic(&board, 400, 300, hom);
        // Defocus blur (squares are ~30 px): sigma 1.5 and 3 px.
        for (sigma, limit) in [(1.5f32, 0.05), (3.0, 0.1)] {
            let img = gaussian(&sharp, sigma);
            let d = detect(&img, &board, &DetectOptions::default()).unwrap_or_else(|e| panic!("blur {sigma}: {e}"));
            let e = worst_error(&d, &board, &hom);
            assert!(e < limit, "blur sigma {sigma}: worst corner error {e} px");
        }
        // Light falling across the board (to 60 %, and to 15 %), vignetting to 73 % at the image
        // corners, uniform noise of +-2 DN (squares 30 and 220 DN). The gradient-orthogonality
        // refinement is biased by the light's own gradient (flat squares then have gradients too):
        // measured 0.057 px worst at 40 % falloff, 0.11 px at 85 % (0.02 px with neither).
        for (falloff, limit) in [(0.4f32, 0.08), (0.85, 0.17)] {
            let mut lit = gaussian(&sharp, 1.0);
            let mut state = 0x2545_f491_4f6c_dd1du64;
            let (w, h) = (lit.width, lit.height);
            for y in 0..h {
                for x in 0..w {
                    let gain = 1.0 - falloff * x as f32 / (w - 1) as f32;
                    let r2 = ((x as f32 - 200.0).powi(2) + (y as f32 - 150.0).powi(2)) / (300.0f32).powi(2);
                    let vignette = (1.0 / (1.0 + 0.25 * r2)).powi(2);
                    state ^= state << 13;
                    state ^= state >> 7;
                    state ^= state << 17;
                    let noise = ((state >> 40) as f32 / (1u64 << 24) as f32 - 0.5) * 4.0;
                    let v = &mut lit.data[y * w + x];
                    *v = *v * gain * vignette + noise;
                }
            }
            let d = detect(&lit, &board, &DetectOptions::default())
                .unwrap_or_else(|e| panic!("light falloff {falloff}: {e}"));
            let e = worst_error(&d, &board, &hom);
            println!("light falloff {falloff}: worst corner error {e:.3} px");
            assert!(e < limit, "light falloff {falloff}: worst corner error {e} px");
        }
        // The same board shifted half out of the image: rejected as partial (or not found), never
        // returned with corners that are not the board's.
        let cut_hom = nalgebra::Matrix3::new(31.0, 4.0, -110.0, -3.0, 29.0, 50.7, 0.0002, 0.0003, 1.0);
        let cut = synthetic(&board, 400, 300, cut_hom);
        match detect(&cut, &board, &DetectOptions::default()) {
            Err(Rejection::Partial { .. } | Rejection::WrongCount { .. } | Rejection::NotFound { .. }) => {}
            other => panic!("a cut board must be rejected: {other:?}"),
        }
    }

    #[test]
    fn all_opencv_sample_views_are_detected() {
        let board = testdata::board();
        for side in ["left", "right"] {
            for k in testdata::VIEWS {
                let img = testdata::load(side, k);
                let d = detect(&img, &board, &DetectOptions::default()).unwrap_or_else(|e| panic!("{side}{k:02}: {e}"));
                assert_eq!(d.corners.len(), 54);
                // First corner nearest the origin; rows along the 9-corner axis.
                let c0 = d.corners[0];
                for c in [d.corners[8], d.corners[45], d.corners[53]] {
                    assert!(
                        c0.norm() <= c.norm(),
                        "{side}{k:02}: first corner not nearest the origin"
                    );
                }
            }
        }
    }
}

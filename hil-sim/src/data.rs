//! The shared reference data (`../shared/data`): where it is and how to read its tables.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};

/// Finds the reference data folder: `explicit`, else `$SPECFUSE_DATA`, else `shared/data`
/// beside the repository this binary was built from, else `../shared/data` above the
/// working directory or any of its ancestors.
pub fn locate(explicit: Option<&Path>) -> Result<PathBuf> {
    let mut tried = Vec::new();
    let mut candidates: Vec<PathBuf> = Vec::new();
    if let Some(p) = explicit {
        candidates.push(p.to_path_buf());
    }
    if let Some(p) = std::env::var_os("SPECFUSE_DATA") {
        candidates.push(PathBuf::from(p));
    }
    candidates.push(Path::new(env!("CARGO_MANIFEST_DIR")).join("../../shared/data"));
    if let Ok(cwd) = std::env::current_dir() {
        for a in cwd.ancestors() {
            candidates.push(a.join("shared/data"));
            candidates.push(a.join("../shared/data"));
        }
    }
    for c in candidates {
        if c.join("spectra").is_dir() && c.join("sensors").is_dir() {
            return Ok(c.canonicalize().unwrap_or(c));
        }
        tried.push(c.display().to_string());
        if explicit.is_some() && tried.len() == 1 {
            bail!(
                "--data {}: not a reference data folder (needs spectra/ and sensors/)",
                tried[0]
            );
        }
    }
    bail!(
        "reference data not found (tried {}); pass --data DIR or set SPECFUSE_DATA to the shared/data folder",
        tried.first().cloned().unwrap_or_default()
    )
}

/// A numeric CSV table with a header row.
pub struct Table {
    pub columns: Vec<String>,
    pub rows: Vec<Vec<f64>>,
}

impl Table {
    pub fn read(path: &Path) -> Result<Table> {
        let text = std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
        let mut lines = text.lines();
        let columns: Vec<String> = lines
            .next()
            .with_context(|| format!("{}: empty file", path.display()))?
            .split(',')
            .map(|s| s.trim().to_string())
            .collect();
        let mut rows = Vec::new();
        for (n, line) in lines.enumerate() {
            if line.trim().is_empty() {
                continue;
            }
            let row: Vec<f64> = line
                .split(',')
                .map(|s| {
                    let s = s.trim();
                    if s.is_empty() {
                        Ok(f64::NAN)
                    } else {
                        s.parse::<f64>()
                    }
                })
                .collect::<Result<_, _>>()
                .with_context(|| format!("{}: line {}: not numeric", path.display(), n + 2))?;
            rows.push(row);
        }
        Ok(Table { columns, rows })
    }

    /// Column index by exact name.
    pub fn col(&self, name: &str) -> Result<usize> {
        self.columns
            .iter()
            .position(|c| c == name)
            .with_context(|| format!("column {name:?} not found"))
    }

    /// `(x, y)` pairs of two columns, skipping rows where either is missing.
    pub fn xy(&self, x: usize, y: usize) -> (Vec<f64>, Vec<f64>) {
        let mut xs = Vec::new();
        let mut ys = Vec::new();
        for r in &self.rows {
            if let (Some(&a), Some(&b)) = (r.get(x), r.get(y)) {
                if a.is_finite() && b.is_finite() {
                    xs.push(a);
                    ys.push(b);
                }
            }
        }
        (xs, ys)
    }
}

//! Every `specfuse_u3v::fuzzing` function (the cargo-fuzz targets in `fuzz/`) over deterministic
//! mutations of valid encodings: seeded xorshift bit flips, byte writes, truncations, insertions,
//! deletions, splices and fresh random bytes. A stable, seconds-long stand-in for `cargo fuzz run`.
//!
//! `U3V_WRITE_FUZZ_CORPUS=1 cargo test -p specfuse-u3v --test fuzz_smoke` also writes the seeds to
//! `fuzz/corpus/<target>/` as a starting corpus for cargo-fuzz.

use specfuse_u3v::fuzzing::{self, TARGETS};

const INPUTS_PER_TARGET: usize = 20_000;

/// Extra seeds beyond `fuzzing::seeds`: inputs written by other encoders.
fn extra_seeds(name: &str) -> Vec<Vec<u8>> {
    match name {
        "genicam_zip" => vec![
            include_bytes!("data/genicam_deflated.zip").to_vec(),
            include_bytes!("data/genicam_stored.zip").to_vec(),
        ],
        // The kernel document's CmdIntrIN capture (see tests/usbip_golden.rs).
        "usbip_urb" => vec![[
            0x00, 0x00, 0x00, 0x01, 0x00, 0x00, 0x0d, 0x05, 0x00, 0x01, 0x00, 0x0f, 0x00, 0x00, 0x00, 0x01, 0x00, 0x00,
            0x00, 0x01, 0x00, 0x00, 0x02, 0x00, 0x00, 0x00, 0x00, 0x40, 0xff, 0xff, 0xff, 0xff, 0x00, 0x00, 0x00, 0x00,
            0x00, 0x00, 0x00, 0x04, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00,
        ]
        .to_vec()],
        _ => vec![],
    }
}

struct XorShift(u64);

impl XorShift {
    fn next(&mut self) -> u64 {
        let mut x = self.0;
        x ^= x << 13;
        x ^= x >> 7;
        x ^= x << 17;
        self.0 = x;
        x
    }

    fn below(&mut self, n: usize) -> usize {
        if n == 0 {
            0
        } else {
            (self.next() % n as u64) as usize
        }
    }
}

const INTERESTING: [u8; 8] = [0x00, 0x01, 0x7F, 0x80, 0xFE, 0xFF, 0x10, 0x40];

fn mutate(r: &mut XorShift, seeds: &[Vec<u8>]) -> Vec<u8> {
    let mut v = seeds[r.below(seeds.len())].clone();
    if r.below(16) == 0 {
        // Fresh random bytes of a random length.
        let n = r.below(600);
        return (0..n).map(|_| r.next() as u8).collect();
    }
    for _ in 0..1 + r.below(4) {
        match r.below(8) {
            0 if !v.is_empty() => {
                let at = r.below(v.len());
                v[at] ^= 1 << r.below(8);
            }
            1 if !v.is_empty() => {
                let at = r.below(v.len());
                v[at] = if r.below(2) == 0 {
                    INTERESTING[r.below(INTERESTING.len())]
                } else {
                    r.next() as u8
                };
            }
            2 => {
                let keep = r.below(v.len() + 1);
                v.truncate(keep);
            }
            3 => {
                let at = r.below(v.len() + 1);
                let n = 1 + r.below(8);
                let bytes: Vec<u8> = (0..n).map(|_| r.next() as u8).collect();
                v.splice(at..at, bytes);
            }
            4 if !v.is_empty() => {
                let at = r.below(v.len());
                let n = 1 + r.below((v.len() - at).min(16));
                v.drain(at..at + n);
            }
            5 if !v.is_empty() => {
                // Overwrite a little-endian u16 / u32 field with an edge value.
                let at = r.below(v.len());
                let value: u32 = [0, 1, 0xFFFF, 0xFFFF_FFFF, 0x8000_0000, 64, 0x7FFF][r.below(7)];
                for (k, b) in value.to_le_bytes().iter().enumerate().take(2 + 2 * r.below(2)) {
                    if let Some(x) = v.get_mut(at + k) {
                        *x = *b;
                    }
                }
            }
            6 => {
                // Splice: the front of this input, the back of another seed.
                let other = &seeds[r.below(seeds.len())];
                let cut = r.below(v.len() + 1);
                let from = r.below(other.len() + 1);
                v.truncate(cut);
                v.extend_from_slice(&other[from..]);
            }
            _ if !v.is_empty() => {
                // Duplicate a slice in place.
                let at = r.below(v.len());
                let n = 1 + r.below((v.len() - at).min(32));
                let dup = v[at..at + n].to_vec();
                v.splice(at..at, dup);
            }
            _ => v.push(r.next() as u8),
        }
    }
    v
}

#[test]
fn every_target_survives_mutated_valid_inputs() {
    let write_corpus = std::env::var_os("U3V_WRITE_FUZZ_CORPUS").is_some();
    for (i, &(name, f)) in TARGETS.iter().enumerate() {
        let mut seeds = fuzzing::seeds(name);
        assert!(!seeds.is_empty(), "{name} has no seeds");
        seeds.extend(extra_seeds(name));
        if write_corpus {
            let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
                .join("fuzz/corpus")
                .join(name);
            std::fs::create_dir_all(&dir).unwrap();
            for (k, s) in seeds.iter().enumerate() {
                std::fs::write(dir.join(format!("seed-{k}")), s).unwrap();
            }
        }
        for s in &seeds {
            assert!(f(s), "{name} rejects its own seed {s:02x?}");
        }
        // A few inputs of every other target too: parsers must cope with each other's bytes.
        let mut pool = seeds.clone();
        for &(other, _) in TARGETS {
            pool.extend(fuzzing::seeds(other).into_iter().take(1));
        }
        let mut r = XorShift(0x9E37_79B9_7F4A_7C15 ^ (i as u64 + 1).wrapping_mul(0xD1B5_4A32_D192_ED03));
        let mut accepted = 0;
        for k in 0..INPUTS_PER_TARGET {
            let input = if k % 8 == 7 {
                mutate(&mut r, &pool)
            } else {
                mutate(&mut r, &seeds)
            };
            accepted += usize::from(f(&input));
        }
        // The invariants after a successful decode must actually run, not only the error paths.
        println!("{name}: {accepted} of {INPUTS_PER_TARGET} mutated inputs accepted");
        assert!(
            accepted >= INPUTS_PER_TARGET / 100,
            "{name}: only {accepted} accepted inputs"
        );
    }
}

#[test]
fn every_target_has_a_cargo_fuzz_binary() {
    let fuzz = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("fuzz");
    let manifest = std::fs::read_to_string(fuzz.join("Cargo.toml")).unwrap();
    let mut files: Vec<String> = std::fs::read_dir(fuzz.join("fuzz_targets"))
        .unwrap()
        .map(|e| e.unwrap().file_name().into_string().unwrap())
        .collect();
    files.sort();
    let mut names: Vec<String> = TARGETS.iter().map(|(n, _)| format!("{n}.rs")).collect();
    names.sort();
    assert_eq!(files, names, "fuzz/fuzz_targets/ holds one file per fuzzing function");
    for (name, _) in TARGETS {
        let src = std::fs::read_to_string(fuzz.join("fuzz_targets").join(format!("{name}.rs"))).unwrap();
        assert!(
            src.contains(&format!("specfuse_u3v::fuzzing::{name}(")),
            "{name}.rs calls its function"
        );
        assert!(
            manifest.contains(&format!("name = \"{name}\"\npath = \"fuzz_targets/{name}.rs\"")),
            "fuzz/Cargo.toml has a [[bin]] for {name}"
        );
    }
}

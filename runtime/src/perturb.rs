//! Named camera changes for robustness checks: what `eval --perturb`, `render --perturb` and
//! `runtime robustness` apply to every frame before the backbone.
//!
//! Each is one fixed setting of `photometric::Photometric` (the same code that randomises the
//! generated worlds' views), so the arithmetic lives in one place: per channel in f32, then
//! rounded and clamped to 0–255.
//!
//! | name | change |
//! |---|---|
//! | `dark` | every channel × 0.6 |
//! | `bright` | × 1.3 + 20 |
//! | `tint` | R × 1.15, G × 1, B × 0.85 |
//! | `blur` | Gaussian blur, σ = 1 px (separable, edges clamped) |
//! | `noise` | Gaussian noise, σ = 12 on 0–255, seeded per frame |
//! | `random` | a random camera per frame, drawn as the generated worlds' views are (`Photometric::random`) |
//!
//! The first five are the robustness table's changes (`Perturbation::CHANGES`); `random` is for training the
//! navigator on what other cameras show (`render --perturb random --seed S`), not one of the changes it is tested on.
//!
//! The noise of a frame depends on the seed and on which frame it is (map, node, absolute
//! direction), never on the order frames are read in: the live frames of a pose and the atlas's
//! frames of the same views get the same noise, and `render --perturb noise --seed S` writes
//! exactly the frames `eval --perturb noise --seed S` sees.

use anyhow::{anyhow, Result};

use crate::photometric::Photometric;
use crate::sail::named_enum;

named_enum!(
    /// A named camera change.
    Perturbation { Dark = "dark", Bright = "bright", Tint = "tint", Blur = "blur", Noise = "noise", Random = "random" }
);

impl Perturbation {
    /// The camera changes of the robustness table (`runtime robustness`), in its order.
    pub const CHANGES: [Perturbation; 5] = [Perturbation::Dark, Perturbation::Bright, Perturbation::Tint, Perturbation::Blur, Perturbation::Noise];

    /// Parses a name, with an error that lists the names.
    pub fn from_arg(s: &str) -> Result<Perturbation> {
        Perturbation::parse(&s.to_ascii_lowercase()).ok_or_else(|| {
            let names: Vec<&str> = Perturbation::ALL.iter().map(|p| p.name()).collect();
            let all = if s == "all" { " (all of them, with the clean baseline: `runtime robustness`)" } else { "" };
            anyhow!("unknown perturbation {s:?}: use one of {}{all}", names.join(", "))
        })
    }

    /// What it does, for tables and help.
    pub fn describe(self) -> &'static str {
        match self {
            Perturbation::Dark => "x0.6",
            Perturbation::Bright => "x1.3 + 20",
            Perturbation::Tint => "R x1.15, G x1, B x0.85",
            Perturbation::Blur => "Gaussian blur, sigma 1 px",
            Perturbation::Noise => "Gaussian noise, sigma 12",
            Perturbation::Random => "a random camera per frame (the generated worlds' ranges)",
        }
    }

    /// The photometric setting; `noise_seed` only matters for `Noise` and `Random` (which draws all of it).
    pub fn photometric(self, noise_seed: u64) -> Photometric {
        let base = Photometric::IDENTITY;
        match self {
            Perturbation::Dark => Photometric { brightness: 0.6, ..base },
            Perturbation::Bright => Photometric { brightness: 1.3, offset: 20.0, ..base },
            Perturbation::Tint => Photometric { tint: [1.15, 1.0, 0.85], ..base },
            Perturbation::Blur => Photometric { blur_sigma: 1.0, ..base },
            Perturbation::Noise => Photometric { noise_sigma: 12.0, noise_seed, ..base },
            Perturbation::Random => Photometric::random(noise_seed),
        }
    }
}

/// A camera change and the seed of its noise.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Perturb {
    pub kind: Perturbation,
    pub seed: u64,
}

/// SplitMix64's finaliser: a bijective mix of 64 bits.
fn mix(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9e37_79b9_7f4a_7c15);
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

/// The identity of one frame for its noise: the view from node (x, y) of `map` in absolute
/// direction `dir` (degrees).
pub fn node_frame_key(map: &str, x: i32, y: i32, dir: u16) -> u64 {
    let mut h = mix(0x5341_494c); // "SAIL"
    for b in map.bytes() {
        h = mix(h ^ b as u64);
    }
    for v in [x as i64 as u64, y as i64 as u64, dir as u64] {
        h = mix(h ^ v);
    }
    h
}

/// The identity of augmented view `k` (`aug_{k:05}.png`) of `map`.
pub fn aug_frame_key(map: &str, k: usize) -> u64 {
    mix(node_frame_key(map, i32::MIN, i32::MIN, 0) ^ k as u64)
}

impl Perturb {
    pub fn new(kind: Perturbation, seed: u64) -> Perturb {
        Perturb { kind, seed }
    }

    /// Applies the change in place to the RGB frame (`size` × `size` × 3, row-major) whose
    /// identity is `key` (e.g. `node_frame_key`); the noise is seeded from (seed, key).
    pub fn apply(&self, rgb: &mut [u8], size: u32, key: u64) {
        self.kind.photometric(mix(self.seed ^ mix(key))).apply(rgb, size);
    }

    /// `apply` to the view from node (x, y) of `map` in absolute direction `dir`.
    pub fn apply_node(&self, rgb: &mut [u8], size: u32, map: &str, x: i32, y: i32, dir: u16) {
        self.apply(rgb, size, node_frame_key(map, x, y, dir));
    }

    /// "noise (seed 3)" or "dark".
    pub fn label(&self) -> String {
        match self.kind {
            Perturbation::Noise | Perturbation::Random => format!("{} (seed {})", self.kind.name(), self.seed),
            k => k.name().to_string(),
        }
    }
}

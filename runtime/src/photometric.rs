//! Photometric randomisation of rendered frames: what changes between cameras, exposures and
//! lighting but not what the scene is (for training a backbone on generated worlds).
//!
//! Works on the RGB bytes `Scene::render` returns. Deterministic: one seed gives the same bytes
//! on every platform (IEEE arithmetic only, the blur kernel from `exp_neg`, noise from SplitMix64,
//! pixels in a fixed order).

use crate::math::{exp_neg, Rng};

/// One draw of the photometric parameters. `Photometric::IDENTITY` leaves a frame unchanged.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Photometric {
    /// Gain on every channel.
    pub brightness: f32,
    /// Gain on the distance from mid-grey (applied before `brightness`).
    pub contrast: f32,
    /// Per-channel gain (colour cast).
    pub tint: [f32; 3],
    /// Added to every channel after the gains, on the 0–255 scale (an exposure offset; 0 in
    /// `random`).
    pub offset: f32,
    /// Gaussian blur, σ in pixels (0: none).
    pub blur_sigma: f32,
    /// Gaussian sensor noise, σ on the 0–255 scale (0: none).
    pub noise_sigma: f32,
    /// Seed of the noise.
    pub noise_seed: u64,
}

/// Ranges of `Photometric::random`.
pub const BRIGHTNESS: (f64, f64) = (0.6, 1.4);
pub const CONTRAST: (f64, f64) = (0.75, 1.3);
pub const TINT: (f64, f64) = (0.85, 1.15);
/// Share of frames that are blurred, and the range of σ (pixels).
pub const BLUR_SHARE: f64 = 0.35;
pub const BLUR_SIGMA: (f64, f64) = (0.3, 1.2);
/// Share of frames with sensor noise, and the range of σ (0–255).
pub const NOISE_SHARE: f64 = 0.85;
pub const NOISE_SIGMA: (f64, f64) = (1.0, 12.0);

impl Photometric {
    pub const IDENTITY: Photometric = Photometric { brightness: 1.0, contrast: 1.0, tint: [1.0; 3], offset: 0.0, blur_sigma: 0.0, noise_sigma: 0.0, noise_seed: 0 };

    /// Parameters drawn from `seed` within the ranges above.
    pub fn random(seed: u64) -> Photometric {
        let mut r = Rng::new(seed);
        let brightness = r.range(BRIGHTNESS.0, BRIGHTNESS.1) as f32;
        let contrast = r.range(CONTRAST.0, CONTRAST.1) as f32;
        let tint = [0; 3].map(|_| r.range(TINT.0, TINT.1) as f32);
        let blur = r.unit() < BLUR_SHARE;
        let blur_sigma = r.range(BLUR_SIGMA.0, BLUR_SIGMA.1) as f32;
        let noisy = r.unit() < NOISE_SHARE;
        let noise_sigma = r.range(NOISE_SIGMA.0, NOISE_SIGMA.1) as f32;
        let noise_seed = r.next_u64();
        Photometric {
            brightness,
            contrast,
            tint,
            offset: 0.0,
            blur_sigma: if blur { blur_sigma } else { 0.0 },
            noise_sigma: if noisy { noise_sigma } else { 0.0 },
            noise_seed,
        }
    }

    /// Applies, in place, to an RGB frame of `size` × `size` (row-major, 3 bytes a pixel): blur
    /// (the optics), then contrast about mid-grey, brightness and tint (exposure, light colour),
    /// the offset, then sensor noise, rounded and clamped to 0..=255.
    pub fn apply(&self, rgb: &mut [u8], size: u32) {
        let size = size as usize;
        assert_eq!(rgb.len(), size * size * 3, "frame is not {size} × {size} × 3 bytes");
        let mut v: Vec<f32> = rgb.iter().map(|&b| b as f32).collect();
        if self.blur_sigma > 0.0 {
            blur(&mut v, size, self.blur_sigma);
        }
        let gain = self.tint.map(|t| self.brightness * t);
        let mut rng = Rng::new(self.noise_seed);
        for (k, x) in v.iter_mut().enumerate() {
            let mut c = ((*x - 127.5) * self.contrast + 127.5) * gain[k % 3] + self.offset;
            if self.noise_sigma > 0.0 {
                c += gauss(&mut rng) * self.noise_sigma;
            }
            *x = c;
        }
        for (b, x) in rgb.iter_mut().zip(&v) {
            *b = (x + 0.5).clamp(0.0, 255.0) as u8;
        }
    }
}

/// Approximately standard normal: the sum of four uniforms (16 bits each of one draw), centred
/// and scaled to unit variance (Irwin–Hall; within ±3.46).
fn gauss(rng: &mut Rng) -> f32 {
    let z = rng.next_u64();
    let mut s = 0.0f32;
    for q in 0..4 {
        s += (((z >> (16 * q)) & 0xffff) as f32 + 0.5) * (1.0 / 65536.0);
    }
    (s - 2.0) * 1.732_050_8
}

/// Separable Gaussian blur of an interleaved RGB f32 frame, edges clamped.
fn blur(v: &mut [f32], size: usize, sigma: f32) {
    let r = ((3.0 * sigma).ceil() as usize).clamp(1, 8);
    let mut w: Vec<f32> = (0..=r).map(|i| exp_neg((i * i) as f32 / (2.0 * sigma * sigma))).collect();
    let sum: f32 = w[0] + 2.0 * w[1..].iter().sum::<f32>();
    for x in &mut w {
        *x /= sum;
    }
    let mut tmp = vec![0.0f32; v.len()];
    let at = |i: isize| i.clamp(0, size as isize - 1) as usize;
    // Along rows into tmp, then along columns back into v: the same taps in both passes.
    let pass = |src: &[f32], dst: &mut [f32], along_rows: bool| {
        for y in 0..size {
            for x in 0..size {
                // The pixel k along the pass's line, and where (x, y) stands on it.
                let at_k = |k: usize| if along_rows { y * size + k } else { k * size + x };
                let c = if along_rows { x } else { y };
                for ch in 0..3 {
                    let mut a = w[0] * src[(y * size + x) * 3 + ch];
                    for (i, &wi) in w.iter().enumerate().skip(1) {
                        let (lo, hi) = (at(c as isize - i as isize), at(c as isize + i as isize));
                        a += wi * (src[at_k(lo) * 3 + ch] + src[at_k(hi) * 3 + ch]);
                    }
                    dst[(y * size + x) * 3 + ch] = a;
                }
            }
        }
    };
    pass(v, &mut tmp, true);
    pass(&tmp, v, false);
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frame(size: usize) -> Vec<u8> {
        (0..size * size * 3).map(|k| ((k * 37 + k / 7) % 256) as u8).collect()
    }

    #[test]
    fn identity_keeps_the_bytes() {
        let f = frame(16);
        let mut g = f.clone();
        Photometric::IDENTITY.apply(&mut g, 16);
        assert_eq!(f, g);
    }

    #[test]
    fn same_seed_same_bytes_and_parameters_in_range() {
        let mut seen_blur = false;
        let mut seen_sharp = false;
        for s in 0..200u64 {
            let p = Photometric::random(s);
            assert_eq!(p, Photometric::random(s));
            assert!((0.6..=1.4).contains(&p.brightness) && (0.75..=1.3).contains(&p.contrast));
            assert!(p.tint.iter().all(|t| (0.85..=1.15).contains(t)));
            assert!(p.blur_sigma == 0.0 || (0.3..=1.2).contains(&p.blur_sigma));
            assert!(p.noise_sigma <= 12.0);
            seen_blur |= p.blur_sigma > 0.0;
            seen_sharp |= p.blur_sigma == 0.0;
            let (mut a, mut b) = (frame(12), frame(12));
            p.apply(&mut a, 12);
            p.apply(&mut b, 12);
            assert_eq!(a, b);
        }
        assert!(seen_blur && seen_sharp);
    }

    #[test]
    fn brightness_noise_and_blur_do_what_they_say() {
        let flat = vec![100u8; 8 * 8 * 3];
        let mut p = Photometric::IDENTITY;
        p.brightness = 1.2;
        let mut a = flat.clone();
        p.apply(&mut a, 8);
        assert!(a.iter().all(|&b| b == 120), "{:?}", &a[..3]);
        // Blur keeps a flat frame flat and spreads a single bright pixel.
        let mut p = Photometric::IDENTITY;
        p.blur_sigma = 1.0;
        let mut a = flat.clone();
        p.apply(&mut a, 8);
        assert_eq!(a, flat);
        let mut dot = vec![0u8; 9 * 9 * 3];
        dot[(4 * 9 + 4) * 3] = 255;
        p.apply(&mut dot, 9);
        assert!(dot[(4 * 9 + 4) * 3] < 100 && dot[(4 * 9 + 5) * 3] > 0 && dot[(5 * 9 + 4) * 3] > 0);
        // Noise: zero mean, σ about as asked.
        let mut p = Photometric::IDENTITY;
        p.noise_sigma = 10.0;
        p.noise_seed = 3;
        let mut a = vec![128u8; 64 * 64 * 3];
        p.apply(&mut a, 64);
        let n = a.len() as f64;
        let mean = a.iter().map(|&b| b as f64).sum::<f64>() / n;
        let sd = (a.iter().map(|&b| (b as f64 - mean).powi(2)).sum::<f64>() / n).sqrt();
        assert!((mean - 128.0).abs() < 0.5 && (sd - 10.0).abs() < 0.7, "mean {mean}, sd {sd}");
    }
}

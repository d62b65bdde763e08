//! Which of tract's matrix-product kernels the plans' small row counts run (below `plan`: it only
//! speaks to tract-linalg's kernel choice, at plan time).
//!
//! The head and decoder are planned for 1, 2, 4, 8 and beam-width rows (`model::Model`). tract picks
//! an x86 kernel per product with a cost model fitted on one AMD part; on this project's AMD EPYC
//! (AVX2, no AVX-512) it picks padded tiles for 2 and 4 rows (16x5: 5 lanes for 2 or 4 rows) and the
//! load-bound 8x8 for 8, where tract's own kernels that tile the rows exactly (40x2; 24x4, once or
//! twice) are faster. `runtime profile --rows R`, the two choices in turn, runtime/PERFORMANCE.md "Ninth session".
//! Products with 16 columns (n = 16) run 24x4 too, where tract picks 8x8: in the backbone's plan of
//! the tenth session (Im2col, NCHW) its fourth convolution over 16 positions took 0.97-1.03 of the
//! third's time against 1.06-1.22 (five rounds, `runtime profile --graph backbone`). In the product
//! plan (morton.rs) n = 16 is the first product's 16 channels, where tract picks 24x4 as well, and
//! the last product's 16 positions, where 24x4 and 8x8 were level within this machine's noise.
//! Other row counts keep tract's choice (at 10 rows, 16x5 twice: no other kernel was faster), as
//! does every machine with AVX-512 (not measured here).

use tract_linalg::isa::{Arch, Isa, IsaSet};
use tract_linalg::mmm::{Query, Suitable};
use tract_linalg::mmm_tiers::MmmTier;
use tract_onnx::prelude::DatumType;

/// The kernel for `n` rows (columns of the product) of f32, by tract's name; None leaves the choice to tract's tiers below.
pub fn exact_width(n: Option<usize>) -> Option<&'static str> {
    match n {
        Some(2) => Some("fma_mmm_f32_40x2"),
        Some(4 | 8 | 16) => Some("fma_mmm_f32_24x4"),
        _ => None,
    }
}

fn preferred(_: &IsaSet, accumulator: DatumType, query: &Query, _: &[Suitable]) -> Option<&'static str> {
    if accumulator != DatumType::F32 || query.weight != DatumType::F32.into() || query.activation != DatumType::F32 {
        return None;
    }
    exact_width(query.n)
}

// Above tract's own x86 tiers (precedences 1-8): asked first, and a name the query cannot reach
// defers to them (tract_linalg::mmm_tiers::preferred).
inventory::submit! {
    MmmTier {
        arch: Some(Arch::X86_64),
        precedence: 20,
        name: "sailnav exact-width small rows",
        applies: |isa| isa.has(Isa::X86_64Fma) && !isa.has(Isa::X86_64Avx512f),
        preferred,
    }
}

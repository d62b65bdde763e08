//! `runtime fuzz` in small: every target's mutated cases return (none panics, none breaks its contract),
//! and the cases reach both sides of each target (some accepted, some refused), so the mutations are
//! neither all harmless nor all garbage. The benchmark run is `runtime fuzz` (100 000 cases per target; README).

use sailnav::fuzz::{fuzz, TARGETS};
use sailnav::sail::sail_dir;

mod common;
use common::root;

#[test]
fn every_target_returns_on_mutated_inputs_and_reaches_both_verdicts() {
    let r = fuzz(&[], 5_000, 1, &sail_dir(None), &root().join("models/vg-jelly"), &mut |_| {}).unwrap();
    assert_eq!(r.targets.iter().map(|t| t.target).collect::<Vec<_>>(), TARGETS);
    for t in &r.targets {
        assert_eq!(t.failures, 0, "{}: {:?}", t.target, t.first_failure);
        assert_eq!(t.accepted + t.refused, 5_000, "{}", t.target);
        assert!(t.accepted > 0 && t.refused > 0, "{}: accepted {} refused {}", t.target, t.accepted, t.refused);
    }
}

#[test]
fn an_unknown_target_is_refused_by_name() {
    let e = fuzz(&["nope".to_string()], 10, 1, &sail_dir(None), &root().join("models/vg-jelly"), &mut |_| {}).unwrap_err();
    assert!(e.to_string().contains("unknown fuzz target \"nope\""), "{e}");
}

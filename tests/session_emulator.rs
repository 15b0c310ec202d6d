//! End to end over the emulator on a pty with the simulated camera: a real
//! (small) policy checkpoint drives in autonomy, a scripted pad overrides,
//! and the next MOTION frame on the wire is zero.

#![allow(clippy::unwrap_used)] // tests: a panic is the failure

use cathnav::control::bench::{run_override_bench, write_small_checkpoint};

#[test]
fn autonomy_over_the_emulator_then_a_pad_override_puts_zero_on_the_wire() {
    let dir = tempfile::tempdir().unwrap();
    let ck = dir.path().join("policy");
    write_small_checkpoint(&ck, 3).unwrap();
    let r = run_override_bench(3, Some(&ck), dir.path(), |_| {}).unwrap();
    assert_eq!(r.overrides, 3, "{r:?}");
    // Only a frame already on its way (sent by the tick before the loop saw
    // the pad) may precede the zero: the tick that sees the pad sends zero.
    assert!(r.max_nonzero_after_event <= 1, "{r:?}");
    assert!(r.interventions_seen >= 2, "the loop handed back for the override: {r:?}");
    assert!(r.latencies_ms.iter().all(|&l| l < 1000.0));
    eprintln!("override latency over {} runs: p50 {:.1} ms, max {:.1} ms: {:?} ({} nonzero at most)", r.overrides, r.p50_ms, r.max_ms, r.latencies_ms, r.max_nonzero_after_event);
}

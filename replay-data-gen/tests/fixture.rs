//! The committed fixture (tests/fixtures/replay) is what its README's command produces.

use std::path::Path;

#[test]
fn committed_fixture_matches_a_fresh_simulation() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../tests/fixtures/replay");
    let stored = replay_data_gen::load_frames(&dir).unwrap();
    assert_eq!(stored.len(), 3);
    let fresh = replay_data_gen::simulate_in(
        "street-small",
        "vlp16",
        3,
        7,
        replay_data_gen::sim::OutputFrame::Sensor,
    )
    .unwrap();
    for (i, (a, b)) in stored.iter().zip(&fresh).enumerate() {
        assert_eq!(a.seq, i as u64 + 1);
        assert_eq!(
            a, b,
            "frame {i} differs from a fresh simulation: regenerate tests/fixtures/replay (see its README)"
        );
    }
    assert_eq!(stored[1].stamp_ns - stored[0].stamp_ns, 100_000_000);
}

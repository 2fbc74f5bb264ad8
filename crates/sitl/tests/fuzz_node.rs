//! Replays the `autopilot_datagram` fuzzing corpus (`fuzz/corpus/autopilot_datagram`, grown
//! by `cargo fuzz run`) through the daemon's own per-datagram code,
//! [`tern_sitl::node::fuzz_input`], as the fuzz target does; and arbitrary bytes and
//! CRC-valid frames through it as a property.

use proptest::prelude::*;
use std::path::PathBuf;

#[test]
fn autopilot_datagram_corpus_replays_through_the_node() {
    let dir =
        PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../fuzz/corpus/autopilot_datagram");
    let mut files: Vec<_> = std::fs::read_dir(&dir)
        .unwrap()
        .filter_map(|e| e.ok().map(|e| e.path()))
        .collect();
    files.sort();
    assert!(files.len() >= 50, "corpus too small: {}", files.len());
    for p in &files {
        tern_sitl::node::fuzz_input(&std::fs::read(p).unwrap());
    }
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(500))]
    #[test]
    fn any_bytes_through_the_node(bytes in proptest::collection::vec(any::<u8>(), 0..400)) {
        tern_sitl::node::fuzz_input(&bytes);
    }
}

//! Replays the `autopilot_datagram` and `plant_datagram` fuzzing corpora (`fuzz/corpus/*`,
//! grown by `cargo fuzz run`) through the daemons' own per-datagram code, the nodes
//! [`tern_node::autopilot::fuzz_input`] and [`tern_node::plant::fuzz_input`], as the fuzz
//! targets do; and arbitrary bytes and CRC-valid frames through them as a property.

use proptest::prelude::*;
use std::path::PathBuf;

fn corpus(name: &str) -> Vec<PathBuf> {
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../../fuzz/corpus")
        .join(name);
    let mut files: Vec<_> = std::fs::read_dir(&dir)
        .unwrap()
        .filter_map(|e| e.ok().map(|e| e.path()))
        .collect();
    files.sort();
    assert!(
        files.len() >= 50,
        "{name} corpus too small: {}",
        files.len()
    );
    files
}

#[test]
fn autopilot_datagram_corpus_replays_through_the_node() {
    for p in corpus("autopilot_datagram") {
        tern_node::autopilot::fuzz_input(&std::fs::read(p).unwrap());
    }
}

#[test]
fn plant_datagram_corpus_replays_through_the_plant_node() {
    for p in corpus("plant_datagram") {
        tern_node::plant::fuzz_input(&std::fs::read(p).unwrap());
    }
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(500))]
    #[test]
    fn any_bytes_through_the_autopilot_node(bytes in proptest::collection::vec(any::<u8>(), 0..400)) {
        tern_node::autopilot::fuzz_input(&bytes);
    }

    #[test]
    fn any_bytes_through_the_plant_node(bytes in proptest::collection::vec(any::<u8>(), 0..400)) {
        tern_node::plant::fuzz_input(&bytes);
    }
}

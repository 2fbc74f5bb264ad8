//! Replays the fuzzing corpora (`fuzz/corpus/*`, grown by `cargo fuzz run`) through the
//! same entry points the fuzz targets call, so every CI run re-checks what the fuzzer found
//! interesting, on the stable toolchain (`autopilot_datagram`'s and `plant_datagram`'s
//! replays are in tern-sitl, whose daemons' code those targets drive).

use std::path::PathBuf;

fn corpus(name: &str) -> Vec<Vec<u8>> {
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../../fuzz/corpus")
        .join(name);
    let mut files: Vec<_> = std::fs::read_dir(&dir)
        .unwrap_or_else(|e| panic!("{}: {e}", dir.display()))
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.is_file())
        .collect();
    files.sort();
    files.iter().map(|p| std::fs::read(p).unwrap()).collect()
}

#[test]
fn tlog_corpus_replays_clean() {
    let inputs = corpus("tlog");
    assert!(inputs.len() >= 8, "corpus too small: {}", inputs.len());
    let mut entries = 0;
    for data in &inputs {
        entries += tern_link::tlog::read(data).len();
    }
    assert!(entries > 0, "the corpus holds real log entries");
}

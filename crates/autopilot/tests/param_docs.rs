//! `docs/parameters.md` is the parameter table as the vehicle serves it: every name, range,
//! default and meaning, in index order, rendered from [`tern_autopilot::params::PARAMS`] and
//! compared byte for byte (`TERN_BLESS=1 cargo test -p tern-autopilot --test param_docs`
//! rewrites it after a change to the table). The parameter count the docs state is checked
//! too.

use std::path::PathBuf;
use tern_autopilot::params::{self, PARAMS};
use tern_autopilot::{AutopilotConfig, VehicleSettings};

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../..")
}

fn render() -> String {
    let cfg = AutopilotConfig::default();
    let s = VehicleSettings::default();
    let mut out = String::from(
        "# Parameters\n\n\
         The vehicle's parameters, as a ground station reads and writes them (PARAM_FLOAT, names at\n\
         most 16 characters, indices stable). A write outside the range is refused and answered\n\
         with the value in force; parameters that would rebuild the observer are refused while\n\
         armed. Defaults are those of a vehicle started without a scenario's `[autopilot]`\n\
         table. This page is generated from the table and checked by a test\n\
         (`crates/autopilot/tests/param_docs.rs`).\n\n\
         | # | name | range | default | meaning |\n| --- | --- | --- | --- | --- |\n",
    );
    for (i, p) in PARAMS.iter().enumerate() {
        let default = params::get(&cfg, &s, i).expect("every parameter reads");
        let kind = if p.integer { ", integer" } else { "" };
        out += &format!(
            "| {i} | `{}` | [{}, {}]{kind} | {} | {} |\n",
            p.name, p.min, p.max, default, p.doc
        );
    }
    out
}

#[test]
fn the_parameter_page_is_the_table() {
    let path = root().join("docs/parameters.md");
    let want = render();
    if std::env::var_os("TERN_BLESS").is_some() {
        std::fs::write(&path, &want).unwrap();
    }
    let have = std::fs::read_to_string(&path).unwrap_or_default();
    assert!(
        have == want,
        "docs/parameters.md is not the table; rerun with TERN_BLESS=1:\n{want}"
    );
}

#[test]
fn the_docs_state_the_parameter_count() {
    let n = PARAMS.len();
    for doc in ["README.md", "docs/design.md"] {
        let text = std::fs::read_to_string(root().join(doc)).unwrap();
        assert!(
            text.contains(&format!("{n} float parameters")),
            "{doc} does not say {n} float parameters"
        );
    }
}

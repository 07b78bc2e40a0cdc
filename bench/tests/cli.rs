//! Every benchmark binary answers `--help` without running and refuses an unknown flag.

use std::process::Command;

const BINARIES: [&str; 4] = [
    env!("CARGO_BIN_EXE_ipc-hop"),
    env!("CARGO_BIN_EXE_policy-engine"),
    env!("CARGO_BIN_EXE_planner-tick"),
    env!("CARGO_BIN_EXE_sim-throughput"),
];

#[test]
fn help_prints_usage_and_an_unknown_flag_is_an_error() {
    for binary in BINARIES {
        let help = Command::new(binary).arg("--help").output().unwrap();
        let text = String::from_utf8_lossy(&help.stdout);
        assert!(
            help.status.success() && text.contains("Usage:"),
            "{binary}: {text}"
        );
        let typo = Command::new(binary).arg("--qiuck").output().unwrap();
        let error = String::from_utf8_lossy(&typo.stderr);
        assert_eq!(typo.status.code(), Some(2), "{binary}: {error}");
        assert!(error.contains("--qiuck"), "{binary}: {error}");
    }
}

//! Every fuzz target starts from inputs that decode, and a short run of each finds no panic (the
//! CI's share of fuzzing; `matchingd-fuzz --seconds 600` is the long run).

use std::time::Duration;

#[test]
fn each_target_runs_a_second_without_a_panic() {
    for target in matchingd_fuzz::targets() {
        let seeds = (target.seeds)();
        assert!(!seeds.is_empty(), "{}", target.name);
        for (i, seed) in seeds.iter().enumerate() {
            assert!((target.run)(seed), "{}: seed {i} is refused", target.name);
        }
        let report = matchingd_fuzz::fuzz(&target, Duration::from_secs(1), 7);
        assert!(report.executions > seeds.len() as u64, "{}", target.name);
        assert!(
            report.accepted >= seeds.len() as u64 && report.accepted < report.executions,
            "{}: {} of {} accepted",
            target.name,
            report.accepted,
            report.executions
        );
        assert!(
            report.crashes.is_empty(),
            "{}: {} inputs panicked, the first: {}",
            target.name,
            report.crashes.len(),
            report.crashes[0].1
        );
    }
}

#[test]
fn mutation_keeps_a_fixed_size_input_s_length_and_changes_it() {
    let mut rng = matchingd_fuzz::Rng::new(3);
    let seed = vec![0u8; 64];
    let mut changed = 0;
    for _ in 0..100 {
        let mut input = seed.clone();
        matchingd_fuzz::mutate(&mut input, &mut rng, false);
        assert_eq!(input.len(), 64);
        changed += usize::from(input != seed);
    }
    assert!(changed > 80, "{changed} of 100 mutated");
}

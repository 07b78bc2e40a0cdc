//! Progress bars of the long commands (evaluation, dataset generation, the pipeline and stream
//! benchmarks), on stderr; indicatif draws nothing when stderr is not a terminal (the journal, a
//! redirected log), so their output stays clean.

use indicatif::{ProgressBar, ProgressStyle};

/// A bar of `len` steps, each one `unit` ("episodes", "sets", "s"), with the rate, the time left
/// and the bar's message.
pub fn bar(len: u64, unit: &str) -> ProgressBar {
    let bar = ProgressBar::new(len);
    bar.set_style(
        ProgressStyle::with_template(&format!(
            "{{elapsed_precise}} [{{bar:30}}] {{pos}}/{{len}} {unit} (eta {{eta}}) {{msg}}"
        ))
        .unwrap_or_else(|_| ProgressStyle::default_bar())
        .progress_chars("=> "),
    );
    bar
}

#[cfg(test)]
mod tests {
    #[test]
    fn the_template_is_valid_and_counts_its_steps() {
        let bar = super::bar(3, "episodes");
        bar.inc(2);
        assert_eq!(bar.position(), 2);
        assert_eq!(bar.length(), Some(3));
    }
}

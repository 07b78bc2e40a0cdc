//! Logging to stderr as a robot host reads it: colour only on a terminal (and never with
//! `NO_COLOR`); under systemd (`JOURNAL_STREAM` set) no timestamps of our own, since the journal
//! keeps its own, and each line prefixed with its syslog priority (`<3>` error … `<7>` debug),
//! which journald turns into the entry's priority, so `journalctl -p err` picks out errors.
//! The level comes from `RUST_LOG`, else from `-v`/`-q`; roles started by the supervisor log at
//! the same level.

use std::{io::IsTerminal, sync::OnceLock};

use tracing::{Event, Level, Subscriber};
use tracing_subscriber::{
    EnvFilter, Layer,
    fmt::{
        FmtContext, FormatEvent, FormatFields,
        format::{FmtSpan, Writer},
    },
    layer::SubscriberExt,
    registry::LookupSpan,
    util::SubscriberInitExt,
};

/// The filter directives in effect, for the roles the supervisor starts.
static FILTER: OnceLock<String> = OnceLock::new();

/// The filter for `verbosity` (`-v` per step up, `-q` per step down from `info`).
pub fn level_directive(verbosity: i8) -> &'static str {
    match verbosity {
        i8::MIN..=-2 => "error",
        -1 => "warn",
        0 => "info",
        1 => "debug",
        _ => "trace",
    }
}

/// The syslog priority journald reads from a line's `<N>` prefix.
pub fn journal_priority(level: Level) -> u8 {
    match level {
        Level::ERROR => 3,
        Level::WARN => 4,
        Level::INFO => 6,
        _ => 7,
    }
}

/// Prefixes each event of the inner format with its [`journal_priority`].
struct JournalPriority<F>(F);

impl<S, N, F> FormatEvent<S, N> for JournalPriority<F>
where
    S: Subscriber + for<'a> LookupSpan<'a>,
    N: for<'a> FormatFields<'a> + 'static,
    F: FormatEvent<S, N>,
{
    fn format_event(
        &self,
        ctx: &FmtContext<'_, S, N>,
        mut writer: Writer<'_>,
        event: &Event<'_>,
    ) -> std::fmt::Result {
        write!(writer, "<{}>", journal_priority(*event.metadata().level()))?;
        self.0.format_event(ctx, writer, event)
    }
}

/// Whether colour codes go to stderr: a terminal, and `NO_COLOR` unset or empty.
fn colour() -> bool {
    std::io::stderr().is_terminal() && std::env::var_os("NO_COLOR").is_none_or(|v| v.is_empty())
}

/// Installs the subscriber (see the module doc); `verbosity` is `-v` count minus `-q` count.
pub fn init(verbosity: i8) {
    let directives = std::env::var("RUST_LOG")
        .ok()
        .filter(|d| !d.is_empty())
        .unwrap_or_else(|| level_directive(verbosity).to_owned());
    let filter = EnvFilter::try_new(&directives).unwrap_or_else(|_| EnvFilter::new("info"));
    let _ = FILTER.set(directives);
    // A stage's span closing logs its time (at debug: `RUST_LOG=debug` shows where a frame
    // spent it).
    let fmt = tracing_subscriber::fmt::layer()
        .with_writer(std::io::stderr)
        .with_ansi(colour())
        .with_span_events(FmtSpan::CLOSE);
    let fmt = if std::env::var_os("JOURNAL_STREAM").is_some() {
        fmt.event_format(JournalPriority(
            tracing_subscriber::fmt::format().without_time(),
        ))
        .boxed()
    } else {
        fmt.boxed()
    };
    tracing_subscriber::registry().with(filter).with(fmt).init();
}

/// The filter directives in effect (`info` before [`init`]).
pub fn filter() -> &'static str {
    FILTER.get().map_or("info", String::as_str)
}

#[cfg(test)]
mod tests {
    use std::sync::{Arc, Mutex};

    use super::*;

    /// A writer that keeps what it is given.
    #[derive(Clone, Default)]
    struct Captured(Arc<Mutex<Vec<u8>>>);

    impl std::io::Write for Captured {
        fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
            self.0.lock().unwrap().extend_from_slice(buf);
            Ok(buf.len())
        }
        fn flush(&mut self) -> std::io::Result<()> {
            Ok(())
        }
    }

    #[test]
    fn journal_lines_carry_their_priority_and_no_timestamp_or_colour() {
        let out = Captured::default();
        let writer = out.clone();
        let subscriber = tracing_subscriber::fmt()
            .with_writer(move || writer.clone())
            .with_ansi(false)
            .event_format(JournalPriority(
                tracing_subscriber::fmt::format().without_time(),
            ))
            .finish();
        tracing::subscriber::with_default(subscriber, || {
            tracing::error!("the arm is gone");
            tracing::warn!("a frame dropped");
            tracing::info!("ready");
        });
        let text = String::from_utf8(out.0.lock().unwrap().clone()).unwrap();
        let lines: Vec<&str> = text.lines().collect();
        assert_eq!(lines.len(), 3, "{text}");
        assert!(lines[0].starts_with("<3>") && lines[0].contains("the arm is gone"));
        assert!(lines[1].starts_with("<4>"));
        assert!(lines[2].starts_with("<6>"));
        assert!(!text.contains('\x1b'), "colour codes: {text:?}");
        assert!(!text.contains("Z "), "a timestamp: {text}");
    }

    #[test]
    fn verbosity_steps_through_the_levels() {
        assert_eq!(level_directive(0), "info");
        assert_eq!(level_directive(1), "debug");
        assert_eq!(level_directive(5), "trace");
        assert_eq!(level_directive(-1), "warn");
        assert_eq!(level_directive(-3), "error");
        assert_eq!(journal_priority(Level::DEBUG), 7);
    }
}

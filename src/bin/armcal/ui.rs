//! How a run is shown: progress bars on a terminal, log lines (plain, detailed with -v, or
//! JSON) written above the bars so they do not tear them, and result lines on stdout.

/// How the run is shown: progress bars (on a terminal only) and log lines that do not tear
/// them.
pub struct Ui {
    pub multi: indicatif::MultiProgress,
    bars: bool,
}

/// Writes log lines above the bars.
struct AboveBars(indicatif::MultiProgress);

impl std::io::Write for AboveBars {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        self.0.suspend(|| std::io::stderr().write_all(buf))?;
        Ok(buf.len())
    }
    fn flush(&mut self) -> std::io::Result<()> {
        std::io::stderr().flush()
    }
}

struct IndicatifBar(indicatif::ProgressBar);

impl armcal::util::progress::Bar for IndicatifBar {
    fn inc(&self, n: u64) {
        self.0.inc(n);
    }
    fn message(&self, text: String) {
        self.0.set_message(text);
    }
    fn finish(&self) {
        self.0.finish_and_clear();
    }
}

impl Drop for IndicatifBar {
    fn drop(&mut self) {
        self.0.finish_and_clear();
    }
}

impl armcal::util::progress::Progress for Ui {
    fn bar(&self, stage: &str, what: &str, total: u64) -> Box<dyn armcal::util::progress::Bar> {
        if !self.bars {
            return armcal::util::progress::Silent.bar(stage, what, total);
        }
        let pb = self.multi.add(indicatif::ProgressBar::new(total));
        let style = indicatif::ProgressStyle::with_template(
            "[{prefix}] {bar:30} {pos}/{len} {wide_msg} {per_sec} eta {eta}",
        )
        .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar());
        pb.set_style(style);
        pb.set_prefix(stage.to_string());
        pb.set_message(what.to_string());
        Box::new(IndicatifBar(pb))
    }
}

impl Ui {
    /// Sets up logging (tracing) and the bars from the global flags.
    pub fn new(quiet: bool, verbose: u8, log_json: bool) -> Ui {
        use std::io::IsTerminal;
        let terminal = std::io::stderr().is_terminal();
        let bars = terminal && !quiet && !log_json;
        let multi = if bars {
            indicatif::MultiProgress::new()
        } else {
            indicatif::MultiProgress::with_draw_target(indicatif::ProgressDrawTarget::hidden())
        };
        let level = match (quiet, verbose) {
            (true, _) => tracing::Level::WARN,
            (false, 0) => tracing::Level::INFO,
            (false, 1) => tracing::Level::DEBUG,
            _ => tracing::Level::TRACE,
        };
        let writer = {
            let m = multi.clone();
            move || AboveBars(m.clone())
        };
        let builder = tracing_subscriber::fmt()
            .with_max_level(level)
            .with_writer(writer)
            .with_ansi(terminal);
        // Plain lines by default (what the stages say), timestamps and sources with -v.
        let _ = if log_json {
            builder.json().try_init()
        } else if verbose > 0 {
            builder.try_init()
        } else {
            builder
                .without_time()
                .with_level(false)
                .with_target(false)
                .try_init()
        };
        Ui { multi, bars }
    }
}

/// A line of results on stdout; a closed pipe (`| head`) is not an error.
pub fn stdout_line(line: &str) {
    use std::io::Write;
    let _ = writeln!(std::io::stdout(), "{line}");
}

/// A line from the pipeline: warnings at warn level, the rest at info.
pub fn print_line(line: &str) {
    if line.contains("] warning:") || line.starts_with("warning:") {
        tracing::warn!("{line}");
    } else {
        tracing::info!("{line}");
    }
}

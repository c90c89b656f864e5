//! Progress bars on the terminal for the library's long stages (datasets, pre-training).

use cogmap_pretrain::progress::Progress;
use indicatif::{ProgressBar, ProgressStyle};

/// An indicatif bar per stage.
#[derive(Debug, Default)]
pub struct Bars {
    bar: Option<ProgressBar>,
}

impl Progress for Bars {
    fn begin(&mut self, stage: &str, total: u64, done: u64) {
        let bar = ProgressBar::new(total);
        let style = ProgressStyle::with_template("{prefix:>22} [{bar:30}] {pos}/{len} {msg} ({elapsed} < {eta})")
            .unwrap_or_else(|_| ProgressStyle::default_bar())
            .progress_chars("=> ");
        bar.set_style(style);
        bar.set_prefix(stage.to_string());
        bar.set_position(done);
        self.bar = Some(bar);
    }

    fn advance(&mut self, done: u64, message: &str) {
        if let Some(b) = &self.bar {
            b.set_position(done);
            if !message.is_empty() {
                b.set_message(message.to_string());
            }
        }
    }

    fn end(&mut self) {
        if let Some(b) = self.bar.take() {
            b.finish();
        }
    }
}

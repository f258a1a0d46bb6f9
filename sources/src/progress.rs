//! Progress bars for long jobs, shown only when stderr is a terminal (never in logs or CI).

use std::io::IsTerminal;

use indicatif::{ProgressBar, ProgressStyle};

/// A bar of `len` steps (a counting spinner when `len` is 0) labelled `label`, or `None` off a
/// terminal.
pub fn bar(len: u64, label: &str) -> Option<ProgressBar> {
    if !std::io::stderr().is_terminal() {
        return None;
    }
    let (pb, template) = if len == 0 {
        (ProgressBar::new_spinner(), "{prefix:>8} [{elapsed_precise}] {spinner} {human_pos} {msg}")
    } else {
        (
            ProgressBar::new(len),
            "{prefix:>8} [{elapsed_precise}] {wide_bar} {percent:>3}% eta {eta}",
        )
    };
    let style =
        ProgressStyle::with_template(template).unwrap_or_else(|_| ProgressStyle::default_bar());
    pb.set_style(style);
    pb.set_prefix(label.to_string());
    Some(pb)
}

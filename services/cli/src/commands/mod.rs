//! One module per subcommand; each has an `Args` (clap) and a `run`.

pub mod bench;
pub mod bench_mesh;
pub mod convert;
pub mod gateway;
pub mod infer;
pub mod init_model;
pub mod robots;
pub mod serve;
pub mod up;
pub mod zenohd;

/// A progress bar for long work, drawn on stderr only when it is a terminal.
pub fn progress_bar(total: u64, what: &str) -> indicatif::ProgressBar {
    let bar = indicatif::ProgressBar::new(total);
    let style = indicatif::ProgressStyle::with_template(
        "{msg:>12} [{bar:40}] {bytes}/{total_bytes} ({eta})",
    )
    .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar())
    .progress_chars("=> ");
    bar.set_style(style);
    bar.set_message(what.to_owned());
    bar
}

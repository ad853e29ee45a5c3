//! The command line that produced a stage's output, recorded in that output (a `command` field
//! of `calibration.json`, `metrics.json`, …) so a report shows the real command rather than a
//! template.
//!
//! A stage run by the `parallax` binary records its process arguments. A stage run in-process
//! by another command (the demo chains stages by parsing argv into the same CLI; the daemon and
//! the studio run jobs) is given its argv with [`enter`] for as long as the guard lives; the
//! innermost one wins. Without one, nothing is recorded in a process that is not `parallax`
//! (a test harness calling a stage) or whose command runs stages inside it
//! ([`RUNS_STAGES_INSIDE`]): a wrong command is worse than none.

use std::cell::RefCell;

thread_local! {
    static STACK: RefCell<Vec<Vec<String>>> = const { RefCell::new(Vec::new()) };
}

/// Name of the binary whose process arguments are a stage command.
const BINARY: &str = "parallax";

/// Subcommands that run other stages in their own process: their process arguments are not
/// the command of the stages they run.
pub const RUNS_STAGES_INSIDE: [&str; 4] = ["demo", "daemon", "studio", "worker"];

/// While alive, [`current`] on this thread returns the argv given to [`enter`].
#[must_use = "the command is recorded only while the guard lives"]
pub struct CommandGuard {
    depth: usize,
}

impl Drop for CommandGuard {
    fn drop(&mut self) {
        STACK.with(|s| s.borrow_mut().truncate(self.depth));
    }
}

/// Declares `argv` (program name first, e.g. `["parallax", "recon", …]`) the command of the
/// stage about to run on this thread.
pub fn enter<I, S>(argv: I) -> CommandGuard
where
    I: IntoIterator<Item = S>,
    S: Into<String>,
{
    let argv: Vec<String> = argv.into_iter().map(Into::into).collect();
    STACK.with(|s| {
        let mut s = s.borrow_mut();
        let depth = s.len();
        s.push(argv);
        CommandGuard { depth }
    })
}

/// Quotes one word for a POSIX shell (unchanged when it needs no quoting).
pub fn shell_quote(w: &str) -> String {
    let plain = !w.is_empty()
        && w.chars().all(|c| {
            c.is_ascii_alphanumeric()
                || matches!(c, '-' | '_' | '.' | '/' | ',' | ':' | '=' | '+' | '@' | '%')
        });
    if plain {
        w.to_string()
    } else {
        format!("'{}'", w.replace('\'', r"'\''"))
    }
}

/// The argv of the stage running on this thread: the innermost [`enter`], else this process's
/// arguments when the program is `parallax` (its path shortened to the name) and its command
/// is not one of [`RUNS_STAGES_INSIDE`], else `None`.
pub fn current_argv() -> Option<Vec<String>> {
    if let Some(a) = STACK.with(|s| s.borrow().last().cloned()) {
        return Some(a);
    }
    process_command(std::env::args().collect())
}

fn process_command(mut args: Vec<String>) -> Option<Vec<String>> {
    let prog = args.first()?;
    let name = std::path::Path::new(prog).file_name()?.to_str()?;
    if name != BINARY {
        return None;
    }
    // The subcommand is the first word that is not an option (`parallax --log debug recon …`
    // has none that takes a value before the subcommand but `--log`).
    let mut words = args.iter().skip(1);
    let sub = loop {
        match words.next() {
            Some(w) if w == "--log" => {
                words.next();
            }
            Some(w) if w.starts_with('-') => {}
            other => break other,
        }
    };
    if sub.is_some_and(|s| RUNS_STAGES_INSIDE.contains(&s.as_str())) {
        return None;
    }
    args[0] = BINARY.to_string();
    Some(args)
}

/// This process's arguments when the program is `parallax` (its path shortened to the
/// name), whatever its subcommand: for a command of [`RUNS_STAGES_INSIDE`] that is itself a
/// stage (`studio gather`) to declare with [`enter`].
pub fn process_argv() -> Option<Vec<String>> {
    let mut args: Vec<String> = std::env::args().collect();
    let name = std::path::Path::new(args.first()?).file_name()?.to_str()?;
    if name != BINARY {
        return None;
    }
    args[0] = BINARY.to_string();
    Some(args)
}

/// [`current_argv`] as one shell-quoted line, the form stages record in their `command` field.
pub fn current() -> Option<String> {
    current_argv().map(|a| {
        a.iter()
            .map(|w| shell_quote(w))
            .collect::<Vec<_>>()
            .join(" ")
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn innermost_command_wins_and_guards_restore() {
        // The test harness is not `parallax`: nothing is recorded outside a guard.
        assert_eq!(current(), None);
        {
            let _a = enter(["parallax", "demo", "--out", "x y"]);
            assert_eq!(current().as_deref(), Some("parallax demo --out 'x y'"));
            {
                let _b = enter(["parallax", "recon", "--dataset", "it's"]);
                assert_eq!(
                    current().as_deref(),
                    Some(r"parallax recon --dataset 'it'\''s'")
                );
            }
            assert_eq!(current().as_deref(), Some("parallax demo --out 'x y'"));
        }
        assert_eq!(current(), None);
        let argv = |a: &[&str]| a.iter().map(|s| s.to_string()).collect::<Vec<_>>();
        assert_eq!(
            process_command(argv(&["/usr/bin/parallax", "recon", "--out", "r"])),
            Some(argv(&["parallax", "recon", "--out", "r"]))
        );
        assert_eq!(
            process_command(argv(&["parallax", "--log", "debug", "demo", "--out", "d"])),
            None,
            "the demo's stages record the demo's command only through enter"
        );
        assert_eq!(process_command(argv(&["cargo-test-bin", "recon"])), None);
        assert_eq!(shell_quote(""), "''");
        assert_eq!(shell_quote("a/b.json"), "a/b.json");
        assert_eq!(shell_quote("$HOME"), "'$HOME'");
    }
}

//! Command results on standard output, written the way Unix tools write them: when the reader
//! goes away (`experiment domains | head -3`) the program ends quietly with status 141, as if
//! killed by SIGPIPE, instead of panicking in `println!`.
//!
//! SIGPIPE itself stays ignored (Rust's default). The student and experiment programs also
//! write to sockets, and hyper writes with `writev(2)`, which raises SIGPIPE on a connection the
//! peer has reset: with the default disposition a teacher killed mid-call would kill the
//! student too. Ignored, it is an `EPIPE` error on that one connection, which the student
//! retries like any other transport failure.

use std::io::Write;

/// The exit status of a program whose standard output was closed under it (128 + SIGPIPE).
pub const BROKEN_PIPE_STATUS: i32 = 141;

/// Write `text` to standard output and flush it. A closed pipe ends the process with
/// [`BROKEN_PIPE_STATUS`]; any other write error is reported on standard error, then the same.
pub fn write(text: &str) {
    let mut out = std::io::stdout().lock();
    if let Err(e) = out.write_all(text.as_bytes()).and_then(|()| out.flush()) {
        if e.kind() != std::io::ErrorKind::BrokenPipe {
            eprintln!("error: cannot write to standard output: {e}");
        }
        std::process::exit(BROKEN_PIPE_STATUS);
    }
}

/// `print!` through [`write()`].
#[macro_export]
macro_rules! out {
    ($($arg:tt)*) => { $crate::stdout::write(&format!($($arg)*)) };
}

/// `println!` through [`write()`].
#[macro_export]
macro_rules! outln {
    () => { $crate::stdout::write("\n") };
    ($($arg:tt)*) => { $crate::stdout::write(&format!("{}\n", format_args!($($arg)*))) };
}

//! A serial line in raw mode (termios through libc: no udev, no serialport crate), and
//! pseudo-terminal pairs for the simulated trigger box.

use std::ffi::CString;
use std::io;
use std::os::fd::{AsRawFd, FromRawFd, OwnedFd, RawFd};
use std::os::unix::ffi::OsStrExt;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use super::{LineIo, MAX_LINE_BYTES};

/// Bytes buffered without a newline before they are handed up as one (malformed) line, so a
/// device spewing garbage cannot grow the buffer without bound.
const MAX_PENDING_BYTES: usize = 4 * MAX_LINE_BYTES;

fn cvt(r: libc::c_int) -> io::Result<libc::c_int> {
    if r < 0 {
        Err(io::Error::last_os_error())
    } else {
        Ok(r)
    }
}

fn baud_constant(baud: u32) -> io::Result<libc::speed_t> {
    Ok(match baud {
        9600 => libc::B9600,
        19200 => libc::B19200,
        38400 => libc::B38400,
        57600 => libc::B57600,
        115200 => libc::B115200,
        230400 => libc::B230400,
        460800 => libc::B460800,
        921600 => libc::B921600,
        _ => {
            return Err(io::Error::new(
                io::ErrorKind::InvalidInput,
                format!("baud {baud} not supported (9600 … 921600 standard rates)"),
            ))
        }
    })
}

/// Puts `fd` in raw 8N1 mode at `baud`, non-blocking reads.
fn make_raw(fd: RawFd, baud: u32) -> io::Result<()> {
    let speed = baud_constant(baud)?;
    // SAFETY: termios is plain data; tcgetattr fills it for a valid fd or fails.
    let mut t: libc::termios = unsafe { std::mem::zeroed() };
    // SAFETY: `fd` is open for the duration of the call; `t` is writable.
    cvt(unsafe { libc::tcgetattr(fd, &mut t) })?;
    // SAFETY: `t` is a valid termios from tcgetattr.
    unsafe { libc::cfmakeraw(&mut t) };
    t.c_cflag |= libc::CLOCAL | libc::CREAD;
    t.c_cc[libc::VMIN] = 0;
    t.c_cc[libc::VTIME] = 0;
    // SAFETY: `t` is valid; speed is one of the B* constants.
    cvt(unsafe { libc::cfsetispeed(&mut t, speed) })?;
    // SAFETY: as above.
    cvt(unsafe { libc::cfsetospeed(&mut t, speed) })?;
    // SAFETY: `fd` open, `t` valid.
    cvt(unsafe { libc::tcsetattr(fd, libc::TCSANOW, &t) })?;
    // SAFETY: `fd` open; discarding stale input is what a fresh open wants.
    cvt(unsafe { libc::tcflush(fd, libc::TCIOFLUSH) })?;
    Ok(())
}

fn set_nonblocking(fd: RawFd) -> io::Result<()> {
    // SAFETY: fcntl on an open fd with valid commands.
    let flags = cvt(unsafe { libc::fcntl(fd, libc::F_GETFL) })?;
    // SAFETY: as above.
    cvt(unsafe { libc::fcntl(fd, libc::F_SETFL, flags | libc::O_NONBLOCK) })?;
    Ok(())
}

/// Waits until `fd` is readable (or writable with `POLLOUT`), at most `timeout`. `Ok(false)` on
/// timeout. A hang-up with nothing to read is reported as readable so `read` sees EOF/EIO.
pub(crate) fn poll_fd(fd: RawFd, events: libc::c_short, timeout: Duration) -> io::Result<bool> {
    let mut p = libc::pollfd {
        fd,
        events,
        revents: 0,
    };
    let ms = timeout.as_millis().min(i32::MAX as u128) as libc::c_int;
    loop {
        // SAFETY: one valid pollfd.
        let r = unsafe { libc::poll(&mut p, 1, ms) };
        if r < 0 {
            let e = io::Error::last_os_error();
            if e.kind() == io::ErrorKind::Interrupted {
                continue;
            }
            return Err(e);
        }
        return Ok(r > 0);
    }
}

/// Reads what is available into `buf`; `Ok(0)` means end of file.
pub(crate) fn read_some(fd: RawFd, buf: &mut Vec<u8>) -> io::Result<usize> {
    let mut chunk = [0u8; 256];
    // SAFETY: `chunk` is writable for its length.
    let n = unsafe { libc::read(fd, chunk.as_mut_ptr().cast(), chunk.len()) };
    if n < 0 {
        return Err(io::Error::last_os_error());
    }
    buf.extend_from_slice(&chunk[..n as usize]);
    Ok(n as usize)
}

/// Writes all of `bytes` to a non-blocking fd.
pub(crate) fn write_all_fd(fd: RawFd, mut bytes: &[u8], timeout: Duration) -> io::Result<()> {
    let deadline = Instant::now() + timeout;
    while !bytes.is_empty() {
        // SAFETY: `bytes` is readable for its length.
        let n = unsafe { libc::write(fd, bytes.as_ptr().cast(), bytes.len()) };
        if n < 0 {
            let e = io::Error::last_os_error();
            match e.kind() {
                io::ErrorKind::Interrupted => continue,
                io::ErrorKind::WouldBlock => {
                    let left = deadline.saturating_duration_since(Instant::now());
                    if left.is_zero() || !poll_fd(fd, libc::POLLOUT, left)? {
                        return Err(io::Error::new(io::ErrorKind::TimedOut, "write timed out"));
                    }
                    continue;
                }
                _ => return Err(e),
            }
        }
        bytes = &bytes[n as usize..];
    }
    Ok(())
}

/// Splits the first line off `buf` (without `\n`), or the whole buffer once it is over-long.
pub fn take_line(buf: &mut Vec<u8>) -> Option<Vec<u8>> {
    if let Some(i) = buf.iter().position(|&b| b == b'\n') {
        let mut line: Vec<u8> = buf.drain(..=i).collect();
        line.pop();
        return Some(line);
    }
    if buf.len() > MAX_PENDING_BYTES {
        return Some(std::mem::take(buf));
    }
    None
}

/// How long `write_line` may block on a full output queue.
const WRITE_TIMEOUT: Duration = Duration::from_millis(500);

/// A serial device (or pty slave) in raw mode, read line by line.
pub struct SerialLine {
    fd: OwnedFd,
    buf: Vec<u8>,
    path: PathBuf,
}

impl SerialLine {
    /// Opens `path` (`/dev/ttyACM0`, a `/dev/serial/by-id/…` link, a pty slave) in raw 8N1 at
    /// `baud`.
    pub fn open(path: &Path, baud: u32) -> io::Result<SerialLine> {
        let c = CString::new(path.as_os_str().as_bytes())
            .map_err(|_| io::Error::new(io::ErrorKind::InvalidInput, "path contains NUL"))?;
        // SAFETY: `c` is a valid NUL-terminated path.
        let raw = cvt(unsafe {
            libc::open(
                c.as_ptr(),
                libc::O_RDWR | libc::O_NOCTTY | libc::O_NONBLOCK | libc::O_CLOEXEC,
            )
        })?;
        // SAFETY: `raw` was just returned by open and is owned by nobody else.
        let fd = unsafe { OwnedFd::from_raw_fd(raw) };
        make_raw(fd.as_raw_fd(), baud)?;
        Ok(SerialLine {
            fd,
            buf: Vec::new(),
            path: path.to_path_buf(),
        })
    }

    /// The device path.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Finds a trigger box's serial device from a rig-file match: a `by-id` path is used as is;
    /// a serial number selects the `/dev/serial/by-id/` link whose name contains it.
    pub fn resolve(m: &parallax_core::capture::DeviceMatch) -> io::Result<PathBuf> {
        use parallax_core::capture::DeviceMatch;
        match m {
            DeviceMatch::ById(p) => Ok(PathBuf::from(p)),
            DeviceMatch::Serial(s) => {
                let dir = Path::new("/dev/serial/by-id");
                let mut hits = Vec::new();
                if let Ok(rd) = std::fs::read_dir(dir) {
                    for e in rd.flatten() {
                        if e.file_name().to_string_lossy().contains(s.as_str()) {
                            hits.push(e.path());
                        }
                    }
                }
                match hits.len() {
                    1 => Ok(hits.remove(0)),
                    0 => Err(io::Error::new(
                        io::ErrorKind::NotFound,
                        format!("no {}/* link contains serial `{s}`", dir.display()),
                    )),
                    _ => Err(io::Error::new(
                        io::ErrorKind::InvalidInput,
                        format!("serial `{s}` matches several devices: {hits:?}"),
                    )),
                }
            }
            DeviceMatch::Ip(ip) => Err(io::Error::new(
                io::ErrorKind::InvalidInput,
                format!("a serial trigger box has no IP address (`{ip}`)"),
            )),
        }
    }
}

impl LineIo for SerialLine {
    fn read_line(&mut self, timeout: Duration) -> io::Result<Option<Vec<u8>>> {
        let deadline = Instant::now() + timeout;
        loop {
            if let Some(l) = take_line(&mut self.buf) {
                return Ok(Some(l));
            }
            let left = deadline.saturating_duration_since(Instant::now());
            if !poll_fd(self.fd.as_raw_fd(), libc::POLLIN, left)? {
                return Ok(None);
            }
            match read_some(self.fd.as_raw_fd(), &mut self.buf) {
                Ok(0) => {
                    return Err(io::Error::new(
                        io::ErrorKind::UnexpectedEof,
                        format!("{}: device closed", self.path.display()),
                    ))
                }
                Ok(_) => {}
                Err(e) if e.kind() == io::ErrorKind::WouldBlock => {}
                Err(e) if e.kind() == io::ErrorKind::Interrupted => {}
                Err(e) => return Err(e),
            }
        }
    }

    fn write_line(&mut self, line: &str) -> io::Result<()> {
        let mut bytes = Vec::with_capacity(line.len() + 1);
        bytes.extend_from_slice(line.as_bytes());
        bytes.push(b'\n');
        write_all_fd(self.fd.as_raw_fd(), &bytes, WRITE_TIMEOUT)
    }
}

/// Opens a pseudo-terminal pair: the master fd (non-blocking, the "device" side a simulated
/// box drives) and the slave's path (what the host opens with [`SerialLine::open`]).
pub fn open_pty_pair() -> io::Result<(OwnedFd, PathBuf)> {
    // SAFETY: posix_openpt returns a new fd or -1.
    let raw = cvt(unsafe { libc::posix_openpt(libc::O_RDWR | libc::O_NOCTTY | libc::O_CLOEXEC) })?;
    // SAFETY: fresh fd, owned here.
    let master = unsafe { OwnedFd::from_raw_fd(raw) };
    // SAFETY: `master` is a pty master.
    cvt(unsafe { libc::grantpt(master.as_raw_fd()) })?;
    // SAFETY: as above.
    cvt(unsafe { libc::unlockpt(master.as_raw_fd()) })?;
    let mut name = [0 as libc::c_char; 128];
    // SAFETY: `name` is writable for its length.
    let r = unsafe { libc::ptsname_r(master.as_raw_fd(), name.as_mut_ptr(), name.len()) };
    if r != 0 {
        return Err(io::Error::from_raw_os_error(r));
    }
    // SAFETY: ptsname_r wrote a NUL-terminated string into `name`.
    let path = unsafe { std::ffi::CStr::from_ptr(name.as_ptr()) };
    let path = PathBuf::from(std::ffi::OsStr::from_bytes(path.to_bytes()));
    set_nonblocking(master.as_raw_fd())?;
    Ok((master, path))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn take_line_splits_and_bounds() {
        let mut b = b"T 1 2\r\nPONG 5\npartial".to_vec();
        assert_eq!(take_line(&mut b).unwrap(), b"T 1 2\r");
        assert_eq!(take_line(&mut b).unwrap(), b"PONG 5");
        assert_eq!(take_line(&mut b), None);
        assert_eq!(b, b"partial");
        let mut junk = vec![b'x'; MAX_PENDING_BYTES + 1];
        assert_eq!(
            take_line(&mut junk).map(|l| l.len()),
            Some(MAX_PENDING_BYTES + 1)
        );
        assert!(junk.is_empty());
    }

    #[test]
    fn unsupported_baud_is_an_error() {
        assert!(baud_constant(12345).is_err());
        assert!(baud_constant(115200).is_ok());
    }
}

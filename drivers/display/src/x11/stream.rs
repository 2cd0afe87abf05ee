//! [`DeadlineStream`]: the X11 socket with a deadline on every blocking
//! wait, so no request, reply or flush can hang on a stalled X server.
//!
//! x11rb's own `DefaultStream` waits in `poll(2)` without a timeout. Its
//! [`Stream`] trait is the seam x11rb offers for this: we wrap the default
//! stream and make `poll` give up with [`io::ErrorKind::TimedOut`] once the
//! deadline set for the current operation has passed. The connection is
//! then in an unknown state (a request may be half written), so the
//! projector treats such a timeout as fatal and stops using the
//! connection. Waiting for Present events does not go through here (the
//! projector polls the socket itself, and a late event is recoverable).

use std::cell::Cell;
use std::io::{self, IoSlice};
use std::os::fd::{AsFd, BorrowedFd};
use std::time::Instant;

use rustix::event::PollFlags;
use x11rb::rust_connection::{DefaultStream, PollMode, Stream};
use x11rb::utils::RawFdContainer;

use crate::poll::wait_ready;

/// The X11 socket with a per-operation deadline. `Send`, not `Sync` (the
/// deadline is a `Cell`): one thread owns the connection.
#[derive(Debug)]
pub(crate) struct DeadlineStream {
    inner: DefaultStream,
    deadline: Cell<Instant>,
}

impl DeadlineStream {
    /// Wraps `inner`; blocking waits give up at `deadline`.
    pub(crate) fn new(inner: DefaultStream, deadline: Instant) -> Self {
        Self {
            inner,
            deadline: Cell::new(deadline),
        }
    }

    /// Sets the deadline of the blocking waits that follow.
    pub(crate) fn set_deadline(&self, deadline: Instant) {
        self.deadline.set(deadline);
    }
}

impl Stream for DeadlineStream {
    fn poll(&self, mode: PollMode) -> io::Result<()> {
        let mut flags = PollFlags::empty();
        if mode.readable() {
            flags |= PollFlags::IN;
        }
        if mode.writable() {
            flags |= PollFlags::OUT;
        }
        if wait_ready(self.inner.as_fd(), flags, self.deadline.get())? {
            Ok(())
        } else {
            Err(io::Error::new(
                io::ErrorKind::TimedOut,
                "the X server did not take or answer a request before the deadline",
            ))
        }
    }

    fn read(&self, buf: &mut [u8], fd_storage: &mut Vec<RawFdContainer>) -> io::Result<usize> {
        self.inner.read(buf, fd_storage)
    }

    fn write(&self, buf: &[u8], fds: &mut Vec<RawFdContainer>) -> io::Result<usize> {
        self.inner.write(buf, fds)
    }

    fn write_vectored(
        &self,
        bufs: &[IoSlice<'_>],
        fds: &mut Vec<RawFdContainer>,
    ) -> io::Result<usize> {
        self.inner.write_vectored(bufs, fds)
    }
}

impl AsFd for DeadlineStream {
    fn as_fd(&self) -> BorrowedFd<'_> {
        self.inner.as_fd()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::os::unix::net::UnixStream;
    use std::time::Duration;

    #[test]
    fn a_silent_peer_times_out_instead_of_hanging() {
        let (ours, _theirs) = UnixStream::pair().unwrap();
        let (stream, _) = DefaultStream::from_unix_stream(ours).unwrap();
        let s = DeadlineStream::new(stream, Instant::now() + Duration::from_millis(20));
        let e = s.poll(PollMode::Readable).unwrap_err();
        assert_eq!(e.kind(), io::ErrorKind::TimedOut);
        // With a fresh deadline the same stream is usable: the deadline
        // only bounds waiting.
        s.set_deadline(Instant::now() + Duration::from_secs(5));
        s.poll(PollMode::Writable).unwrap();
    }

    #[test]
    fn a_talking_peer_is_readable() {
        use std::io::Write;
        let (ours, mut theirs) = UnixStream::pair().unwrap();
        let (stream, _) = DefaultStream::from_unix_stream(ours).unwrap();
        let s = DeadlineStream::new(stream, Instant::now() + Duration::from_secs(5));
        theirs.write_all(b"x").unwrap();
        s.poll(PollMode::Readable).unwrap();
        let mut buf = [0u8; 4];
        assert_eq!(s.read(&mut buf, &mut Vec::new()).unwrap(), 1);
    }
}

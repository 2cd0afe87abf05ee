//! Exclusive device ownership in the type: a [`Slot`] holds a device, and
//! [`Slot::acquire`] hands out at most one [`Lease`] at a time. A second
//! acquirer waits (bounded) until the first lease drops.
//!
//! The lease derefs to the device, so whoever holds it is the only code that
//! can touch the device; dropping the lease gives it back. Waiting is on a
//! `std` condition variable: call it from a device thread or
//! `spawn_blocking`, never from an async task.

use std::fmt;
use std::ops::{Deref, DerefMut};
use std::sync::{Arc, Condvar, Mutex};
use std::time::{Duration, Instant};

use crate::error::{DriverError, Result};

struct State<D> {
    device: Option<D>,
    holder: Option<String>,
}

struct Inner<D> {
    name: String,
    state: Mutex<State<D>>,
    returned: Condvar,
}

/// A shareable handle to one device; clone it freely.
pub struct Slot<D> {
    inner: Arc<Inner<D>>,
}

impl<D> Clone for Slot<D> {
    fn clone(&self) -> Self {
        Self {
            inner: Arc::clone(&self.inner),
        }
    }
}

impl<D> fmt::Debug for Slot<D> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("Slot")
            .field("name", &self.inner.name)
            .field("holder", &self.holder())
            .finish()
    }
}

impl<D> Slot<D> {
    /// A slot owning `device`, named `name` in errors.
    pub fn new(name: impl Into<String>, device: D) -> Self {
        Self {
            inner: Arc::new(Inner {
                name: name.into(),
                state: Mutex::new(State {
                    device: Some(device),
                    holder: None,
                }),
                returned: Condvar::new(),
            }),
        }
    }

    /// The device's name.
    pub fn name(&self) -> &str {
        &self.inner.name
    }

    /// Who holds the lease now, if anyone.
    pub fn holder(&self) -> Option<String> {
        self.lock().holder.clone()
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, State<D>> {
        // A panic while holding the state lock cannot leave it inconsistent
        // (every update is a single assignment), so poisoning is ignored.
        self.inner
            .state
            .lock()
            .unwrap_or_else(|poisoned| poisoned.into_inner())
    }

    /// Takes the device for `holder`, waiting up to `timeout` for the current
    /// holder to drop its lease. Fails with [`DriverError::Busy`] on timeout.
    pub fn acquire(&self, holder: &str, timeout: Duration) -> Result<Lease<D>> {
        let deadline = Instant::now() + timeout;
        let mut state = self.lock();
        loop {
            if let Some(device) = state.device.take() {
                state.holder = Some(holder.to_string());
                return Ok(Lease {
                    device: Some(device),
                    slot: self.clone(),
                });
            }
            let now = Instant::now();
            if now >= deadline {
                return Err(DriverError::Busy {
                    device: self.inner.name.clone(),
                    holder: state.holder.clone().unwrap_or_default(),
                    waited: timeout,
                });
            }
            state = self
                .inner
                .returned
                .wait_timeout(state, deadline - now)
                .unwrap_or_else(|poisoned| poisoned.into_inner())
                .0;
        }
    }

    /// Takes the device only if it is free now.
    pub fn try_acquire(&self, holder: &str) -> Result<Lease<D>> {
        self.acquire(holder, Duration::ZERO)
    }
}

/// Exclusive access to a device until dropped.
pub struct Lease<D> {
    device: Option<D>,
    slot: Slot<D>,
}

impl<D> fmt::Debug for Lease<D> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("Lease")
            .field("device", &self.slot.inner.name)
            .finish()
    }
}

impl<D> Deref for Lease<D> {
    type Target = D;
    fn deref(&self) -> &D {
        self.device.as_ref().expect("a live lease holds its device")
    }
}

impl<D> DerefMut for Lease<D> {
    fn deref_mut(&mut self) -> &mut D {
        self.device.as_mut().expect("a live lease holds its device")
    }
}

impl<D> Drop for Lease<D> {
    fn drop(&mut self) {
        let mut state = self.slot.lock();
        state.device = self.device.take();
        state.holder = None;
        drop(state);
        self.slot.inner.returned.notify_one();
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::mpsc;

    #[test]
    fn one_lease_at_a_time_and_a_second_acquirer_waits() {
        let slot = Slot::new("cam0", 7u32);
        let lease = slot.acquire("job-1", Duration::ZERO).unwrap();
        assert_eq!(*lease, 7);
        assert_eq!(slot.holder().as_deref(), Some("job-1"));
        let err = slot.try_acquire("job-2").unwrap_err();
        assert_eq!(err.code(), "device_busy");
        assert!(err.to_string().contains("job-1"), "{err}");

        let (tx, rx) = mpsc::channel();
        let waiter = {
            let slot = slot.clone();
            std::thread::spawn(move || {
                tx.send("waiting").unwrap();
                let mut l = slot.acquire("job-2", Duration::from_secs(30)).unwrap();
                *l += 1;
                *l
            })
        };
        assert_eq!(rx.recv().unwrap(), "waiting");
        drop(lease);
        assert_eq!(waiter.join().unwrap(), 8);
        assert_eq!(slot.holder(), None);
        assert_eq!(*slot.try_acquire("job-3").unwrap(), 8);
    }
}

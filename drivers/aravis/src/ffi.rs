//! The only unsafe code of the crate: two C calls the safe `aravis` crate
//! does not wrap — reading Aravis's global device list with serial numbers,
//! and installing a fill-pattern callback in an `ArvFakeCamera`.
//!
//! Hand-written because no binding exists: the `aravis` crate has no
//! `arv_fake_camera_set_fill_pattern` and its device list lacks the serial.
#![allow(unsafe_code)]

use std::ffi::{CStr, c_char, c_void};
use std::panic::AssertUnwindSafe;

use aravis::glib::translate::ToGlibPtr;

/// One device in Aravis's list.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ListedDevice {
    /// Aravis device id (`Vendor-Model-Serial` or similar).
    pub id: String,
    /// Physical id (MAC address, USB path).
    pub physical_id: String,
    /// Vendor name.
    pub vendor: String,
    /// Model name.
    pub model: String,
    /// Serial number.
    pub serial: String,
    /// `GigEVision`, `USB3Vision` or `Fake`.
    pub protocol: String,
    /// Network address (GigE Vision), empty otherwise.
    pub address: String,
}

fn owned(p: *const c_char) -> String {
    if p.is_null() {
        return String::new();
    }
    // SAFETY: Aravis returns NUL-terminated strings it owns, valid until the
    // next list update, which cannot happen while the caller holds
    // `ARAVIS_LOCK`; we copy them at once.
    unsafe { CStr::from_ptr(p) }.to_string_lossy().into_owned()
}

/// Updates Aravis's device list and copies it out. The caller holds
/// [`crate::arv::ARAVIS_LOCK`].
pub(crate) fn device_list() -> Vec<ListedDevice> {
    // SAFETY: plain C calls on Aravis's global list, serialised by the
    // caller's lock; indices stay below the count just read.
    unsafe {
        aravis_sys::arv_update_device_list();
        let n = aravis_sys::arv_get_n_devices();
        (0..n)
            .map(|i| ListedDevice {
                id: owned(aravis_sys::arv_get_device_id(i)),
                physical_id: owned(aravis_sys::arv_get_device_physical_id(i)),
                vendor: owned(aravis_sys::arv_get_device_vendor(i)),
                model: owned(aravis_sys::arv_get_device_model(i)),
                serial: owned(aravis_sys::arv_get_device_serial_nbr(i)),
                protocol: owned(aravis_sys::arv_get_device_protocol(i)),
                address: owned(aravis_sys::arv_get_device_address(i)),
            })
            .collect()
    }
}

/// What a fill callback is asked for.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct FillRequest {
    /// Image width, px.
    pub width: u32,
    /// Image height, px.
    pub height: u32,
    /// The fake's frame counter of this frame.
    pub frame_id: u64,
    /// `ExposureTimeAbs`, µs.
    pub exposure_us: u32,
    /// `GainRaw`.
    pub gain_raw: u32,
    /// PFNC code of the pixel format set.
    pub pixel_format: u32,
}

/// The boxed callback the C side holds a pointer to.
pub(crate) type FillFn = dyn Fn(&FillRequest, &mut [u8]) + Send + Sync;

/// The C trampoline: builds the request, lends the buffer's bytes to the
/// Rust callback. Panics are caught (unwinding into C is undefined); the
/// buffer is then left as it was.
unsafe extern "C" fn fill_trampoline(
    buffer: *mut aravis_sys::ArvBuffer,
    data: *mut c_void,
    exposure_us: u32,
    gain_raw: u32,
    pixel_format: aravis_sys::ArvPixelFormat,
) {
    if buffer.is_null() || data.is_null() {
        return;
    }
    // SAFETY: `data` is the `Box<Box<FillFn>>` that `install_fill` leaked
    // and that `clear_fill` frees only after the fake stopped calling us.
    // The buffer is the fake's, alive for the duration of this call; the
    // fake calls us only after checking the buffer holds the payload of the
    // current width, height and pixel format, which is the byte count we
    // lend out. (`arv_buffer_get_data`'s size is the *received* size, still
    // 0 while the fake fills, so it cannot be used.)
    unsafe {
        let callback = &*(data as *const Box<FillFn>);
        let bytes = aravis_sys::arv_buffer_get_data(buffer, std::ptr::null_mut());
        if bytes.is_null() {
            return;
        }
        let request = FillRequest {
            width: u32::try_from(aravis_sys::arv_buffer_get_image_width(buffer)).unwrap_or(0),
            height: u32::try_from(aravis_sys::arv_buffer_get_image_height(buffer)).unwrap_or(0),
            frame_id: aravis_sys::arv_buffer_get_frame_id(buffer),
            exposure_us,
            gain_raw,
            pixel_format,
        };
        // PFNC: bits per pixel in bits 16..24.
        let bits = ((request.pixel_format >> 16) & 0xff) as usize;
        let len = request.width as usize * request.height as usize * bits / 8;
        let slice = std::slice::from_raw_parts_mut(bytes, len);
        let _ = std::panic::catch_unwind(AssertUnwindSafe(|| callback(&request, slice)));
    }
}

/// A fill callback installed in a fake camera; [`clear_fill`] takes it out.
#[derive(Debug)]
pub(crate) struct InstalledFill {
    data: *mut Box<FillFn>,
}

// SAFETY: the pointer is only dereferenced by the fake's thread (through the
// trampoline, under the fake's fill mutex) and freed by `clear_fill`; the
// callback itself is `Send + Sync`.
unsafe impl Send for InstalledFill {}

/// Installs `callback` as `camera`'s fill pattern.
pub(crate) fn install_fill(camera: &aravis::FakeCamera, callback: Box<FillFn>) -> InstalledFill {
    let data = Box::into_raw(Box::new(callback));
    // SAFETY: `camera` is a live ArvFakeCamera; `data` stays valid until
    // `clear_fill`.
    unsafe {
        aravis_sys::arv_fake_camera_set_fill_pattern(
            camera.to_glib_none().0,
            Some(fill_trampoline),
            data.cast(),
        );
    }
    InstalledFill { data }
}

/// Restores the fake's built-in pattern, then frees the callback.
pub(crate) fn clear_fill(camera: &aravis::FakeCamera, fill: InstalledFill) {
    // SAFETY: setting the pattern takes the fake's fill mutex, which a
    // running callback holds: once this returns no call is in flight and
    // none will start, so freeing `data` is sound.
    unsafe {
        aravis_sys::arv_fake_camera_set_fill_pattern(
            camera.to_glib_none().0,
            None,
            std::ptr::null_mut(),
        );
        drop(Box::from_raw(fill.data));
    }
}

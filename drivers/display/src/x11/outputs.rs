//! RandR outputs: what an X server drives ([`query`]), which one a selector
//! means ([`choose_output`]), and the checks that keep its pixels exact —
//! native mode, no rotation or transform ([`check_transform`]), identity
//! gamma ([`set_identity_gamma`]).

use lamina_drivers::{DriverError, Result, Selector};
use x11rb::connection::Connection;
use x11rb::errors::ReplyError;
use x11rb::protocol::randr::{self, ConnectionExt as _};
use x11rb::protocol::xproto;

use crate::gamma;

/// One RandR output as the server reports it.
#[derive(Clone, Debug, PartialEq, Eq)]
pub(crate) struct OutputState {
    /// Output name (`DVI-I-1`, `HDMI-1`; Xvfb: `screen`).
    pub name: String,
    /// Whether a display is attached.
    pub connected: bool,
    /// The CRTC driving it, when it is on.
    pub crtc: Option<CrtcState>,
    /// Its preferred (native) mode sizes, best first; empty without EDID.
    pub preferred: Vec<(u16, u16)>,
}

/// Where and how a CRTC scans out.
#[derive(Clone, Debug, PartialEq, Eq)]
pub(crate) struct CrtcState {
    /// RandR CRTC id.
    pub id: randr::Crtc,
    /// Position of the output in the root window.
    pub x: i16,
    /// Position of the output in the root window.
    pub y: i16,
    /// Scanout width in pixels.
    pub width: u16,
    /// Scanout height in pixels.
    pub height: u16,
    /// RandR rotation/reflection bits.
    pub rotation: u16,
}

impl OutputState {
    /// Whether lamina can project on this output as it is configured,
    /// and if not, what the operator should change.
    pub fn usable(&self, device: &str) -> Result<()> {
        let name = &self.name;
        if !self.connected {
            return Err(DriverError::Disconnected {
                device: format!("{device} output {name}"),
                reason: "nothing is connected to it (check the DVI/HDMI cable)".into(),
            });
        }
        let Some(c) = &self.crtc else {
            return Err(DriverError::InvalidSetting {
                device: format!("{device} output {name}"),
                reason: format!(
                    "the output is connected but off; switch it on at its native mode \
                     (`xrandr --output {name} --auto`)"
                ),
            });
        };
        if c.rotation != u16::from(randr::Rotation::ROTATE0) {
            return Err(DriverError::InvalidSetting {
                device: format!("{device} output {name}"),
                reason: format!(
                    "the output is rotated or reflected; pixels must map 1:1 \
                     (`xrandr --output {name} --rotate normal --reflect normal`)"
                ),
            });
        }
        if !self.preferred.is_empty() && !self.preferred.contains(&(c.width, c.height)) {
            let (w, h) = self.preferred[0];
            return Err(DriverError::InvalidSetting {
                device: format!("{device} output {name}"),
                reason: format!(
                    "the output runs at {}x{} but its native mode is {w}x{h}, so the \
                     projector would rescale the patterns (`xrandr --output {name} --mode {w}x{h}`)",
                    c.width, c.height
                ),
            });
        }
        Ok(())
    }
}

/// All outputs of the screen whose root is `root`.
pub(crate) fn query(
    conn: &impl Connection,
    root: xproto::Window,
) -> std::result::Result<Vec<OutputState>, ReplyError> {
    // RandR 1.3 for GetScreenResourcesCurrent and CRTC transforms; the
    // version must be announced before any other RandR request.
    let _ = conn.randr_query_version(1, 3)?.reply()?;
    let res = conn.randr_get_screen_resources_current(root)?.reply()?;
    let mut out = Vec::with_capacity(res.outputs.len());
    for &output in &res.outputs {
        let info = conn
            .randr_get_output_info(output, res.config_timestamp)?
            .reply()?;
        let size_of = |mode: randr::Mode| {
            res.modes
                .iter()
                .find(|m| m.id == mode)
                .map(|m| (m.width, m.height))
        };
        let preferred = info
            .modes
            .iter()
            .take(usize::from(info.num_preferred))
            .filter_map(|&m| size_of(m))
            .collect();
        let crtc = if info.crtc == x11rb::NONE {
            None
        } else {
            let c = conn
                .randr_get_crtc_info(info.crtc, res.config_timestamp)?
                .reply()?;
            (c.mode != x11rb::NONE).then(|| CrtcState {
                id: info.crtc,
                x: c.x,
                y: c.y,
                width: c.width,
                height: c.height,
                rotation: u16::from(c.rotation),
            })
        };
        out.push(OutputState {
            name: String::from_utf8_lossy(&info.name).into_owned(),
            connected: info.connection == randr::Connection::CONNECTED,
            crtc,
            preferred,
        });
    }
    Ok(out)
}

/// The output `want` names, or the only active one; checked with
/// [`OutputState::usable`].
pub(crate) fn choose_output<'a>(
    outputs: &'a [OutputState],
    want: Option<&str>,
    selector: &Selector,
    device: &str,
) -> Result<&'a OutputState> {
    let chosen = match want {
        Some(name) => outputs.iter().find(|o| o.name == name).ok_or_else(|| {
            tracing::warn!(
                available = ?outputs.iter().map(|o| &o.name).collect::<Vec<_>>(),
                "no X output named {name}"
            );
            DriverError::NotFound {
                role: "projector",
                selector: selector.to_string(),
            }
        })?,
        None => {
            let active: Vec<&OutputState> = outputs
                .iter()
                .filter(|o| o.connected && o.crtc.is_some())
                .collect();
            match active[..] {
                [one] => one,
                [] => {
                    return Err(DriverError::NotFound {
                        role: "projector",
                        selector: selector.to_string(),
                    });
                }
                _ => {
                    let names: Vec<&str> = active.iter().map(|o| o.name.as_str()).collect();
                    return Err(DriverError::BadSelector {
                        selector: selector.to_string(),
                        reason: format!(
                            "{device} has several active outputs ({}); name the projector's \
                             with output=NAME",
                            names.join(", ")
                        ),
                    });
                }
            }
        }
    };
    chosen.usable(device)?;
    Ok(chosen)
}

/// Fails unless the CRTC scans out without a transform (scaling, keystone):
/// pattern pixels must reach the connector 1:1.
pub(crate) fn check_transform(
    conn: &impl Connection,
    crtc: &CrtcState,
    output: &str,
    device: &str,
) -> Result<()> {
    let reply = match conn.randr_get_crtc_transform(crtc.id) {
        Ok(cookie) => cookie.reply(),
        Err(e) => Err(e.into()),
    };
    let t = match reply {
        Ok(r) => r.current_transform,
        // Servers without transform support cannot be scaling either.
        Err(ReplyError::X11Error(_)) => return Ok(()),
        Err(ReplyError::ConnectionError(e)) => {
            return Err(super::connection_error(
                device,
                e,
                "open",
                super::OPEN_TIMEOUT,
            ));
        }
    };
    const ONE: i32 = 1 << 16;
    let m = [
        t.matrix11, t.matrix12, t.matrix13, t.matrix21, t.matrix22, t.matrix23, t.matrix31,
        t.matrix32, t.matrix33,
    ];
    if m != [ONE, 0, 0, 0, ONE, 0, 0, 0, ONE] {
        return Err(DriverError::InvalidSetting {
            device: format!("{device} output {output}"),
            reason: format!(
                "a RandR transform (scale, keystone) is set; pixels must map 1:1 \
                 (`xrandr --output {output} --transform none --scale 1x1`)"
            ),
        });
    }
    Ok(())
}

/// Puts the CRTC's gamma ramp to identity if it is not, and checks that it
/// took. Returns the ramp it replaced (to restore on close), or `None` if it
/// was already identity or the CRTC has no gamma ramp.
pub(crate) fn set_identity_gamma(
    conn: &impl Connection,
    crtc: randr::Crtc,
    output: &str,
    device: &str,
) -> Result<Option<[Vec<u16>; 3]>> {
    let rq = |e: ReplyError| super::reply_error(device, e);
    let cx = |e: x11rb::errors::ConnectionError| {
        super::connection_error(device, e, "open", super::OPEN_TIMEOUT)
    };
    let size = conn
        .randr_get_crtc_gamma_size(crtc)
        .map_err(cx)?
        .reply()
        .map_err(rq)?
        .size;
    if size == 0 {
        return Ok(None);
    }
    let read = || -> Result<[Vec<u16>; 3]> {
        let g = conn
            .randr_get_crtc_gamma(crtc)
            .map_err(cx)?
            .reply()
            .map_err(rq)?;
        Ok([g.red, g.green, g.blue])
    };
    let is_identity = |ramps: &[Vec<u16>; 3]| ramps.iter().all(|r| gamma::passes_8bit_levels(r));
    let before = read()?;
    if is_identity(&before) {
        return Ok(None);
    }
    let ramp = gamma::identity_ramp(usize::from(size));
    conn.randr_set_crtc_gamma(crtc, &ramp, &ramp, &ramp)
        .map_err(cx)?;
    let after = read()?;
    if !is_identity(&after) {
        return Err(DriverError::Unsupported {
            device: format!("{device} output {output}"),
            what: "an identity gamma ramp (the server did not keep it)".into(),
        });
    }
    tracing::info!(output, size, "set the CRTC gamma ramp to identity");
    Ok(Some(before))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn output(name: &str, connected: bool, size: Option<(u16, u16)>) -> OutputState {
        OutputState {
            name: name.into(),
            connected,
            crtc: size.map(|(width, height)| CrtcState {
                id: 7,
                x: 1920,
                y: 0,
                width,
                height,
                rotation: 1,
            }),
            preferred: vec![(1024, 768)],
        }
    }

    fn sel(s: &str) -> Selector {
        s.parse().unwrap()
    }

    #[test]
    fn a_named_output_is_found_and_checked() {
        let outs = [
            output("eDP-1", true, Some((1024, 768))),
            output("DVI-I-1", true, Some((1024, 768))),
        ];
        let s = sel("x11:output=DVI-I-1");
        assert_eq!(
            choose_output(&outs, Some("DVI-I-1"), &s, "d").unwrap().name,
            "DVI-I-1"
        );
        let e = choose_output(&outs, Some("HDMI-9"), &sel("x11:output=HDMI-9"), "d").unwrap_err();
        assert_eq!(e.code(), "device_not_found");
        assert!(e.to_string().contains("HDMI-9"));
    }

    #[test]
    fn without_a_name_exactly_one_active_output_is_needed() {
        let one = [
            output("DVI-I-1", true, Some((1024, 768))),
            output("VGA-1", false, None),
        ];
        assert_eq!(
            choose_output(&one, None, &sel("x11"), "d").unwrap().name,
            "DVI-I-1"
        );
        let two = [
            output("eDP-1", true, Some((1024, 768))),
            output("DVI-I-1", true, Some((1024, 768))),
        ];
        let e = choose_output(&two, None, &sel("x11"), "d").unwrap_err();
        assert_eq!(e.code(), "device_bad_selector");
        assert!(e.to_string().contains("eDP-1, DVI-I-1"), "{e}");
        let none = [output("VGA-1", false, None)];
        assert_eq!(
            choose_output(&none, None, &sel("x11"), "d")
                .unwrap_err()
                .code(),
            "device_not_found"
        );
    }

    #[test]
    fn unusable_configurations_say_what_to_change() {
        let s = sel("x11");
        let off = [output("DVI-I-1", true, None)];
        let e = choose_output(&off, Some("DVI-I-1"), &s, "d").unwrap_err();
        assert_eq!(e.code(), "device_invalid_setting");
        assert!(e.to_string().contains("--auto"), "{e}");
        let unplugged = [output("DVI-I-1", false, None)];
        let e = choose_output(&unplugged, Some("DVI-I-1"), &s, "d").unwrap_err();
        assert_eq!(e.code(), "device_disconnected");
        let scaled = [output("DVI-I-1", true, Some((800, 600)))];
        let e = choose_output(&scaled, Some("DVI-I-1"), &s, "d").unwrap_err();
        assert!(e.to_string().contains("--mode 1024x768"), "{e}");
        let mut rotated = output("DVI-I-1", true, Some((1024, 768)));
        rotated.crtc.as_mut().unwrap().rotation = u16::from(randr::Rotation::ROTATE90);
        let e = rotated.usable("d").unwrap_err();
        assert!(e.to_string().contains("--rotate normal"), "{e}");
        // Without EDID there is no native mode to compare with.
        let mut no_edid = output("DVI-I-1", true, Some((800, 600)));
        no_edid.preferred.clear();
        no_edid.usable("d").unwrap();
    }
}

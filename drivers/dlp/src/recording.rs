//! Reading a USB capture (pcapng from Wireshark/USBPcap on Windows, or from
//! Linux usbmon) into the ordered list of host→device transfers it holds:
//! control transfers with their OUT data, and interrupt/bulk OUT transfers.
//!
//! This is the input of `lamina dlp replay`, for the DLP LightCommander:
//! TI ships it with a Windows DLL and GUI only and publishes no USB
//! protocol, so lamina can resend what TI's own tool sent, byte for byte —
//! a replay of a recording, not an implementation of the protocol. Nothing
//! here interprets the payloads.
//!
//! The pcapng blocks are read with the `pcap-file` crate; the USB pseudo
//! headers are parsed by hand because no crate reads them:
//! - USBPcap (link type 249), `USBPCAP_BUFFER_PACKET_HEADER`, packed, little
//!   endian: `headerLen` u16 @0, `irpId` u64 @2, `status` u32 @10,
//!   `function` u16 @14, `info` u8 @16 (bit 0: PDO→FDO, i.e. completion),
//!   `bus` u16 @17, `device` u16 @19, `endpoint` u8 @21 (bit 7 = IN),
//!   `transfer` u8 @22 (0 iso, 1 interrupt, 2 control, 3 bulk),
//!   `dataLength` u32 @23; control transfers add `stage` u8 @27
//!   (0 setup, 1 data, 2 status, 3 complete). Data starts at `headerLen`.
//! - Linux usbmon (link types 220 and 189), `struct usbmon_packet`: `id` u64
//!   @0, `type` u8 @8 (`S` submit, `C` complete), `xfer_type` u8 @9,
//!   `epnum` u8 @10, `devnum` u8 @11, `busnum` u16 @12, `flag_setup` @14
//!   (0 = setup present), `len_cap` u32 @36, `setup` [u8; 8] @40; data at 64
//!   (220, mmapped) or 48 (189).

use std::collections::HashMap;
use std::io::Cursor;

pub use pcap_file::DataLink;
use pcap_file::pcapng::{Block, PcapNgReader};

/// What kind of OUT transfer, with its addressing.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum TransferKind {
    /// A control transfer (its data, if any, goes host→device).
    Control {
        /// bmRequestType.
        request_type: u8,
        /// bRequest.
        request: u8,
        /// wValue.
        value: u16,
        /// wIndex.
        index: u16,
    },
    /// An interrupt OUT transfer to this endpoint address.
    Interrupt {
        /// Endpoint address (bit 7 clear).
        endpoint: u8,
    },
    /// A bulk OUT transfer to this endpoint address.
    Bulk {
        /// Endpoint address (bit 7 clear).
        endpoint: u8,
    },
}

/// One host→device transfer of the recording.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct OutTransfer {
    /// USB bus (USBPcap: root hub index) as recorded.
    pub bus: u16,
    /// Device address on that bus as recorded.
    pub address: u16,
    /// Control, interrupt or bulk, with addressing.
    pub kind: TransferKind,
    /// The bytes sent.
    pub data: Vec<u8>,
}

impl OutTransfer {
    /// A one-line description for `--dry-run`.
    pub fn describe(&self) -> String {
        let head = match self.kind {
            TransferKind::Control {
                request_type,
                request,
                value,
                index,
            } => format!(
                "control bmRequestType={request_type:#04x} bRequest={request:#04x} wValue={value:#06x} wIndex={index:#06x}"
            ),
            TransferKind::Interrupt { endpoint } => format!("interrupt OUT ep {endpoint:#04x}"),
            TransferKind::Bulk { endpoint } => format!("bulk OUT ep {endpoint:#04x}"),
        };
        let hex: Vec<String> = self.data.iter().map(|b| format!("{b:02x}")).collect();
        format!("{head} len {}: {}", self.data.len(), hex.join(" "))
    }

    /// Whether this is a standard (chapter 9) control request — enumeration
    /// traffic such as GET_DESCRIPTOR or SET_CONFIGURATION, which the host
    /// stack does itself and a replay must not resend.
    pub fn is_standard_request(&self) -> bool {
        matches!(self.kind, TransferKind::Control { request_type, .. } if request_type & 0x60 == 0)
    }
}

/// A device seen in the recording (from a device descriptor it returned).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct RecordedDevice {
    /// Bus as recorded.
    pub bus: u16,
    /// Address as recorded.
    pub address: u16,
    /// idVendor.
    pub vendor_id: u16,
    /// idProduct.
    pub product_id: u16,
}

/// Everything read from one capture.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct Recording {
    /// Host→device transfers, in capture order.
    pub transfers: Vec<OutTransfer>,
    /// Devices whose device descriptor appears in the capture.
    pub devices: Vec<RecordedDevice>,
}

impl Recording {
    /// The (bus, address) pairs that received transfers.
    pub fn targets(&self) -> Vec<(u16, u16)> {
        let mut t: Vec<(u16, u16)> = self.transfers.iter().map(|x| (x.bus, x.address)).collect();
        t.sort_unstable();
        t.dedup();
        t
    }
}

/// Why a capture cannot be read. Its text is one line.
#[derive(Debug, thiserror::Error)]
pub enum RecordingError {
    /// Not a pcapng file, or a damaged one.
    #[error("not a readable pcapng capture: {0}")]
    Pcap(String),
    /// A capture of something other than USB.
    #[error(
        "interface {interface} has link type {linktype:?}, not USBPcap (249) or usbmon (220/189)"
    )]
    NotUsb {
        /// Interface id.
        interface: u32,
        /// Its link type.
        linktype: DataLink,
    },
    /// A packet too short for its pseudo header.
    #[error("packet {packet} is truncated ({len} bytes) for its USB header")]
    Truncated {
        /// Packet number, from 1.
        packet: usize,
        /// Its length.
        len: usize,
    },
}

fn u16le(b: &[u8], at: usize) -> u16 {
    u16::from_le_bytes([b[at], b[at + 1]])
}

fn u32le(b: &[u8], at: usize) -> u32 {
    u32::from_le_bytes([b[at], b[at + 1], b[at + 2], b[at + 3]])
}

fn setup_kind(setup: &[u8]) -> (TransferKind, u16) {
    (
        TransferKind::Control {
            request_type: setup[0],
            request: setup[1],
            value: u16le(setup, 2),
            index: u16le(setup, 4),
        },
        u16le(setup, 6),
    )
}

fn device_descriptor(data: &[u8]) -> Option<(u16, u16)> {
    (data.len() >= 18 && data[0] == 18 && data[1] == 1).then(|| (u16le(data, 8), u16le(data, 10)))
}

/// Parses a pcapng capture.
pub fn parse_pcapng(bytes: &[u8]) -> Result<Recording, RecordingError> {
    let mut reader =
        PcapNgReader::new(Cursor::new(bytes)).map_err(|e| RecordingError::Pcap(e.to_string()))?;
    let mut out = Recording::default();
    // USBPcap control transfers: the setup stage waits for its data stage.
    let mut pending: HashMap<u64, (u16, u16, TransferKind)> = HashMap::new();
    let mut packet = 0usize;
    while let Some(block) = reader.next_block() {
        let block = block.map_err(|e| RecordingError::Pcap(e.to_string()))?;
        let (interface, data) = match block {
            Block::EnhancedPacket(p) => (p.interface_id, p.data.into_owned()),
            Block::SimplePacket(p) => (0, p.data.into_owned()),
            _ => continue,
        };
        packet += 1;
        let linktype = reader
            .interfaces()
            .get(interface as usize)
            .map(|i| i.linktype)
            .ok_or_else(|| {
                RecordingError::Pcap(format!(
                    "packet {packet} names undeclared interface {interface}"
                ))
            })?;
        match linktype {
            DataLink::USBPCAP => usbpcap_packet(&mut out, &mut pending, packet, &data)?,
            DataLink::USB_LINUX_MMAPPED => usbmon_packet(&mut out, packet, &data, 64)?,
            DataLink::USB_LINUX => usbmon_packet(&mut out, packet, &data, 48)?,
            other => {
                return Err(RecordingError::NotUsb {
                    interface,
                    linktype: other,
                });
            }
        }
    }
    Ok(out)
}

fn usbpcap_packet(
    out: &mut Recording,
    pending: &mut HashMap<u64, (u16, u16, TransferKind)>,
    packet: usize,
    d: &[u8],
) -> Result<(), RecordingError> {
    let truncated = || RecordingError::Truncated {
        packet,
        len: d.len(),
    };
    if d.len() < 27 {
        return Err(truncated());
    }
    let header_len = usize::from(u16le(d, 0));
    if header_len < 27 || header_len > d.len() {
        return Err(truncated());
    }
    let irp = u64::from_le_bytes(d[2..10].try_into().expect("8 bytes"));
    let completion = d[16] & 1 != 0;
    let bus = u16le(d, 17);
    let address = u16le(d, 19);
    let endpoint = d[21];
    let transfer = d[22];
    let payload = &d[header_len..];
    match transfer {
        // Control: stage byte at 27.
        2 => {
            if header_len < 28 {
                return Err(truncated());
            }
            let stage = d[27];
            match (stage, completion) {
                (0, false) => {
                    if payload.len() < 8 {
                        return Err(truncated());
                    }
                    let (kind, w_length) = setup_kind(&payload[..8]);
                    let out_dir = payload[0] & 0x80 == 0;
                    if out_dir && w_length > 0 {
                        if payload.len() > 8 {
                            out.transfers.push(OutTransfer {
                                bus,
                                address,
                                kind,
                                data: payload[8..].to_vec(),
                            });
                        } else {
                            pending.insert(irp, (bus, address, kind));
                        }
                    } else if out_dir {
                        out.transfers.push(OutTransfer {
                            bus,
                            address,
                            kind,
                            data: Vec::new(),
                        });
                    }
                }
                (1, false) => {
                    if let Some((bus, address, kind)) = pending.remove(&irp) {
                        out.transfers.push(OutTransfer {
                            bus,
                            address,
                            kind,
                            data: payload.to_vec(),
                        });
                    }
                }
                (1 | 3, true) => {
                    if let Some((vendor_id, product_id)) = device_descriptor(payload) {
                        note_device(out, bus, address, vendor_id, product_id);
                    }
                }
                _ => {}
            }
        }
        1 | 3 if !completion && endpoint & 0x80 == 0 && !payload.is_empty() => {
            let kind = if transfer == 1 {
                TransferKind::Interrupt { endpoint }
            } else {
                TransferKind::Bulk { endpoint }
            };
            out.transfers.push(OutTransfer {
                bus,
                address,
                kind,
                data: payload.to_vec(),
            });
        }
        _ => {}
    }
    Ok(())
}

fn usbmon_packet(
    out: &mut Recording,
    packet: usize,
    d: &[u8],
    header_len: usize,
) -> Result<(), RecordingError> {
    if d.len() < header_len {
        return Err(RecordingError::Truncated {
            packet,
            len: d.len(),
        });
    }
    let kind_byte = d[8];
    let xfer = d[9];
    let endpoint = d[10];
    let address = u16::from(d[11]);
    let bus = u16le(d, 12);
    let setup_present = d[14] == 0;
    let len_cap = (u32le(d, 36) as usize).min(d.len() - header_len);
    let payload = &d[header_len..header_len + len_cap];
    match (kind_byte, xfer) {
        (b'S', 2) if setup_present => {
            let (kind, _) = setup_kind(&d[40..48]);
            if d[40] & 0x80 == 0 {
                out.transfers.push(OutTransfer {
                    bus,
                    address,
                    kind,
                    data: payload.to_vec(),
                });
            }
        }
        (b'C', 2) => {
            if let Some((vendor_id, product_id)) = device_descriptor(payload) {
                note_device(out, bus, address, vendor_id, product_id);
            }
        }
        (b'S', 1 | 3) if endpoint & 0x80 == 0 && !payload.is_empty() => {
            let ep = endpoint & 0x0F;
            let kind = if xfer == 1 {
                TransferKind::Interrupt { endpoint: ep }
            } else {
                TransferKind::Bulk { endpoint: ep }
            };
            out.transfers.push(OutTransfer {
                bus,
                address,
                kind,
                data: payload.to_vec(),
            });
        }
        _ => {}
    }
    Ok(())
}

fn note_device(out: &mut Recording, bus: u16, address: u16, vendor_id: u16, product_id: u16) {
    let dev = RecordedDevice {
        bus,
        address,
        vendor_id,
        product_id,
    };
    if !out.devices.contains(&dev) {
        out.devices.push(dev);
    }
}

/// Builders of USBPcap and usbmon packets, for writing synthetic captures in
/// tests (the inverse of the parsers above, kept next to them).
pub mod synth {
    use std::borrow::Cow;
    use std::time::Duration;

    use pcap_file::DataLink;
    use pcap_file::pcapng::PcapNgWriter;
    use pcap_file::pcapng::blocks::enhanced_packet::EnhancedPacketBlock;
    use pcap_file::pcapng::blocks::interface_description::InterfaceDescriptionBlock;

    /// A pcapng file with one interface of `linktype` holding `packets`.
    pub fn pcapng(linktype: DataLink, packets: &[Vec<u8>]) -> Vec<u8> {
        let mut w = PcapNgWriter::new(Vec::new()).expect("writing to memory");
        w.write_pcapng_block(InterfaceDescriptionBlock {
            linktype,
            snaplen: 65535,
            options: vec![],
        })
        .expect("writing to memory");
        for (i, p) in packets.iter().enumerate() {
            w.write_pcapng_block(EnhancedPacketBlock {
                interface_id: 0,
                timestamp: Duration::from_millis(i as u64),
                original_len: p.len() as u32,
                data: Cow::Borrowed(p),
                options: vec![],
            })
            .expect("writing to memory");
        }
        w.into_inner()
    }

    /// A USBPcap packet: header (27 bytes, or 28 with `stage` for control)
    /// followed by `data`.
    pub fn usbpcap(
        irp: u64,
        completion: bool,
        address: u16,
        endpoint: u8,
        transfer: u8,
        stage: Option<u8>,
        data: &[u8],
    ) -> Vec<u8> {
        let header_len: u16 = if stage.is_some() { 28 } else { 27 };
        let mut p = Vec::new();
        p.extend_from_slice(&header_len.to_le_bytes());
        p.extend_from_slice(&irp.to_le_bytes());
        p.extend_from_slice(&0u32.to_le_bytes()); // status
        p.extend_from_slice(&0u16.to_le_bytes()); // function
        p.push(u8::from(completion));
        p.extend_from_slice(&1u16.to_le_bytes()); // bus
        p.extend_from_slice(&address.to_le_bytes());
        p.push(endpoint);
        p.push(transfer);
        p.extend_from_slice(&(data.len() as u32).to_le_bytes());
        if let Some(s) = stage {
            p.push(s);
        }
        p.extend_from_slice(data);
        p
    }

    /// A usbmon (mmapped, 64-byte header) packet.
    pub fn usbmon(
        kind: u8,
        xfer: u8,
        endpoint: u8,
        address: u8,
        setup: Option<[u8; 8]>,
        data: &[u8],
    ) -> Vec<u8> {
        let mut p = vec![0u8; 64];
        p[8] = kind;
        p[9] = xfer;
        p[10] = endpoint;
        p[11] = address;
        p[12..14].copy_from_slice(&1u16.to_le_bytes());
        p[14] = if setup.is_some() { 0 } else { b'-' };
        p[32..36].copy_from_slice(&(data.len() as u32).to_le_bytes());
        p[36..40].copy_from_slice(&(data.len() as u32).to_le_bytes());
        if let Some(s) = setup {
            p[40..48].copy_from_slice(&s);
        }
        p.extend_from_slice(data);
        p
    }
}

//! Slices as OME-TIFF: the planes of a solve in depth order, 32-bit float,
//! one IFD per plane in the main chain, uncompressed, with
//!
//! - the OME-XML (schema 2016-06) in IFD 0's first `ImageDescription`:
//!   `SizeZ` = the number of slices, the physical pixel size in mm when the
//!   rig's scale is known, and structured annotations with the capture id,
//!   the software, what the values mean and each plane's optical depth `T`
//!   (the `Plane` of slice i links the annotation `Annotation:depth:i`);
//! - ImageJ's own description (`ImageJ=…`, `images=`, `slices=`,
//!   `hyperstack=true`, `unit=`) in a second `ImageDescription` of IFD 0, so
//!   ImageJ without Bio-Formats opens the file as a hyperstack of one channel,
//!   n z-slices and one frame, with a calibrated unit (the description
//!   tifffile writes for a ZYX stack). ImageJ reads the
//!   last `ImageDescription` of the first IFD; OME readers and tifffile
//!   (`description`, `description1`) read the first. This is the layout
//!   Micro-Manager's OME-TIFF stacks use;
//! - `XResolution`/`YResolution` in pixels per mm under `ResolutionUnit` 1
//!   (none), ImageJ's convention when its description names the unit.
//!
//! The `tiff` crate writes everything but the second `ImageDescription`:
//! its directory encoder keeps one entry per tag. That entry is written
//! under tag 271 (`Make`, the tag sorted right after 270, which lamina never
//! writes) and renumbered 270 once the file is complete, leaving the entries
//! sorted. The file is written to memory and then atomically into place.

use std::io::Cursor;
use std::path::Path;

use lamina_solver::Plane;
use tiff::encoder::{Rational, TiffEncoder, colortype};
use tiff::tags::{ResolutionUnit, Tag};

use crate::atomic::write_atomic;
use crate::error::{CaptureError, Result};

/// Where slices came from, written into their metadata.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Provenance {
    /// `lamina 0.1.0`.
    pub software: String,
    /// The capture's id, when it has one.
    pub capture_id: Option<String>,
    /// Millimetres per pixel on the painting, when the rig's scale is known.
    pub mm_per_px: Option<f64>,
}

/// What a slice's values are, in every file's metadata and the README.
pub const VALUE_MEANING: &str = "radiance of the layer at this optical depth, in the units of the dark-corrected camera frames (relative to the flat field when the capture was flat-field corrected); not an absolute reflectance";

/// Tag 271 (`Make`) stands in for the second `ImageDescription`.
const STAND_IN_TAG: u16 = 271;
const IMAGE_DESCRIPTION: u16 = 270;

/// Writes `slices` (shallow to deep, at optical depths `depths`) as the
/// OME-TIFF stack `path`.
pub fn write_ome_stack(
    path: &Path,
    slices: &[&Plane],
    depths: &[f64],
    provenance: &Provenance,
) -> Result<()> {
    let bytes = encode_ome_stack(path, slices, depths, provenance)?;
    write_atomic(path, &bytes).map_err(|e| CaptureError::io(path, e))
}

/// The bytes of [`write_ome_stack`].
pub fn encode_ome_stack(
    path: &Path,
    slices: &[&Plane],
    depths: &[f64],
    provenance: &Provenance,
) -> Result<Vec<u8>> {
    let invalid = |reason: String| CaptureError::invalid(path, reason);
    let first = slices
        .first()
        .ok_or_else(|| invalid("no slices to write".into()))?;
    if depths.len() != slices.len() {
        return Err(invalid(format!(
            "{} slices but {} depths",
            slices.len(),
            depths.len()
        )));
    }
    if let Some(other) = slices.iter().find(|s| !s.same_size(first)) {
        return Err(invalid(format!(
            "slices of different sizes: {}x{} and {}x{}",
            first.width, first.height, other.width, other.height
        )));
    }
    let (width, height) = (
        u32::try_from(first.width).map_err(|e| invalid(e.to_string()))?,
        u32::try_from(first.height).map_err(|e| invalid(e.to_string()))?,
    );
    let ome = ome_xml(width, height, depths, provenance);
    let imagej = imagej_description(slices, provenance);
    let resolution = provenance
        .mm_per_px
        .filter(|mm| mm.is_finite() && *mm > 0.0)
        .map(|mm| Rational {
            n: ((1000.0 / mm).round()).clamp(1.0, u32::MAX as f64) as u32,
            d: 1000,
        });
    let mut buf = Cursor::new(Vec::new());
    let encode_err = |e: tiff::TiffError| invalid(format!("encoder failed: {e}"));
    {
        let mut tiff = TiffEncoder::new(&mut buf).map_err(encode_err)?;
        for (i, slice) in slices.iter().enumerate() {
            let mut image = tiff
                .new_image::<colortype::Gray32Float>(width, height)
                .map_err(encode_err)?;
            if i == 0 {
                let dir = image.encoder();
                dir.write_tag(Tag::ImageDescription, ome.as_str())
                    .map_err(encode_err)?;
                dir.write_tag(Tag::Unknown(STAND_IN_TAG), imagej.as_str())
                    .map_err(encode_err)?;
                dir.write_tag(Tag::Software, provenance.software.as_str())
                    .map_err(encode_err)?;
            }
            if let Some(r) = &resolution {
                image.resolution(ResolutionUnit::None, r.clone());
            }
            image.write_data(&slice.data).map_err(encode_err)?;
        }
    }
    let mut bytes = buf.into_inner();
    renumber_first_ifd_tag(&mut bytes, STAND_IN_TAG, IMAGE_DESCRIPTION)
        .map_err(|reason| invalid(reason.to_string()))?;
    Ok(bytes)
}

/// Renumbers the entry `from` of IFD 0 of a little-endian classic TIFF to
/// `to`, which must sort at the same place among the others.
fn renumber_first_ifd_tag(
    bytes: &mut [u8],
    from: u16,
    to: u16,
) -> std::result::Result<(), &'static str> {
    let u16_at = |b: &[u8], at: usize| b.get(at..at + 2).map(|s| u16::from_le_bytes([s[0], s[1]]));
    if bytes.get(0..4) != Some(b"II*\0") {
        return Err("not a little-endian classic TIFF");
    }
    let ifd = u32::from_le_bytes(bytes[4..8].try_into().map_err(|_| "short header")?) as usize;
    let count = u16_at(bytes, ifd).ok_or("IFD 0 out of the file")? as usize;
    for entry in 0..count {
        let at = ifd + 2 + entry * 12;
        if u16_at(bytes, at).ok_or("IFD 0 entry out of the file")? == from {
            bytes[at..at + 2].copy_from_slice(&to.to_le_bytes());
            return Ok(());
        }
    }
    Err("the stand-in tag is not in IFD 0")
}

fn ome_xml(width: u32, height: u32, depths: &[f64], p: &Provenance) -> String {
    let n = depths.len();
    let physical = p
        .mm_per_px
        .filter(|mm| mm.is_finite() && *mm > 0.0)
        .map(|mm| {
            format!(
                " PhysicalSizeX=\"{mm}\" PhysicalSizeXUnit=\"mm\" PhysicalSizeY=\"{mm}\" PhysicalSizeYUnit=\"mm\""
            )
        })
        .unwrap_or_default();
    let name = match &p.capture_id {
        Some(id) => format!("lamina capture {id}: slices"),
        None => "lamina slices".to_string(),
    };
    let planes: String = (0..n)
        .map(|z| {
            format!(
                "\n      <Plane TheZ=\"{z}\" TheT=\"0\" TheC=\"0\">\n        <AnnotationRef ID=\"Annotation:depth:{z}\"/>\n      </Plane>"
            )
        })
        .collect();
    let depth_annotations: String = depths
        .iter()
        .enumerate()
        .map(|(z, t)| {
            format!(
                "\n    <MapAnnotation ID=\"Annotation:depth:{z}\" Namespace=\"lamina/slice\">\n      <Value>\n        <M K=\"slice\">{z}</M>\n        <M K=\"optical_depth_T\">{t}</M>\n      </Value>\n    </MapAnnotation>"
            )
        })
        .collect();
    let depth_list: Vec<String> = depths.iter().map(|t| format!("{t}")).collect();
    let capture = p
        .capture_id
        .as_deref()
        .map(|id| format!("\n        <M K=\"capture_id\">{}</M>", escape_xml(id)))
        .unwrap_or_default();
    let scale = match p.mm_per_px {
        Some(mm) if mm.is_finite() && mm > 0.0 => format!("{mm} mm per pixel"),
        _ => "unknown (pixels)".to_string(),
    };
    format!(
        r#"<?xml version="1.0" encoding="UTF-8"?>
<OME xmlns="{ns}" xmlns:xsi="http://www.w3.org/2001/XMLSchema-instance" xsi:schemaLocation="{ns} {ns}/ome.xsd" Creator="{software}">
  <Image ID="Image:0" Name="{name}">
    <Description>{n} slices of a multi-frequency illumination solve, shallow to deep, at optical depths T = {depths}. Values: {meaning}. Scale: {scale}.</Description>
    <Pixels ID="Pixels:0" DimensionOrder="XYZCT" Type="float" SignificantBits="32" Interleaved="false" BigEndian="false" SizeX="{width}" SizeY="{height}" SizeZ="{n}" SizeC="1" SizeT="1"{physical}>
      <Channel ID="Channel:0:0" Name="radiance" SamplesPerPixel="1"/>
      <TiffData IFD="0" PlaneCount="{n}"/>{planes}
    </Pixels>
    <AnnotationRef ID="Annotation:capture"/>
  </Image>
  <StructuredAnnotations>
    <MapAnnotation ID="Annotation:capture" Namespace="lamina/capture">
      <Value>{capture}
        <M K="software">{software}</M>
        <M K="optical_depths_T">{depths}</M>
        <M K="values">{meaning}</M>
      </Value>
    </MapAnnotation>{depth_annotations}
  </StructuredAnnotations>
</OME>
"#,
        ns = "http://www.openmicroscopy.org/Schemas/OME/2016-06",
        software = escape_xml(&p.software),
        name = escape_xml(&name),
        depths = depth_list.join(", "),
        meaning = escape_xml(VALUE_MEANING),
    )
}

/// ImageJ's description of a z-stack of 32-bit slices: the count, the unit
/// of the resolution tags, and the display range over every slice.
fn imagej_description(slices: &[&Plane], p: &Provenance) -> String {
    let (mut min, mut max) = (f32::INFINITY, f32::NEG_INFINITY);
    for v in slices
        .iter()
        .flat_map(|s| s.data.iter())
        .filter(|v| v.is_finite())
    {
        min = min.min(*v);
        max = max.max(*v);
    }
    if min > max {
        (min, max) = (0.0, 1.0);
    }
    let unit = match p.mm_per_px {
        Some(mm) if mm.is_finite() && mm > 0.0 => "unit=mm\n",
        _ => "",
    };
    format!(
        "ImageJ=1.11a\nimages={n}\nslices={n}\nhyperstack=true\nmode=grayscale\n{unit}loop=false\nmin={min}\nmax={max}\n",
        n = slices.len()
    )
}

fn escape_xml(s: &str) -> String {
    s.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
        .replace('"', "&quot;")
}

#[cfg(test)]
mod tests {
    use super::*;
    use tiff::decoder::{Decoder, DecodingResult};

    fn plane(w: usize, h: usize, f: impl Fn(usize) -> f32) -> Plane {
        Plane {
            width: w,
            height: h,
            data: (0..w * h).map(f).collect(),
        }
    }

    #[test]
    fn every_plane_round_trips_with_both_descriptions_in_ifd_0() {
        let slices = [
            plane(5, 3, |i| i as f32),
            plane(5, 3, |i| -(i as f32) * 0.5),
        ];
        let p = Provenance {
            software: "lamina 0.1.0".into(),
            capture_id: Some("c-1".into()),
            mm_per_px: Some(0.125),
        };
        let refs: Vec<&Plane> = slices.iter().collect();
        let bytes = encode_ome_stack(Path::new("s.ome.tiff"), &refs, &[4.76, 14.01], &p).unwrap();
        let descriptions = ifd0_descriptions(&bytes);
        assert_eq!(descriptions.len(), 2, "{descriptions:?}");
        let description = &descriptions[0];
        assert!(description.starts_with("<?xml"), "{description}");
        assert!(
            descriptions[1].starts_with(
                "ImageJ=1.11a\nimages=2\nslices=2\nhyperstack=true\nmode=grayscale\nunit=mm\n"
            ),
            "{}",
            descriptions[1]
        );
        let mut d = Decoder::new(Cursor::new(&bytes)).unwrap();
        assert!(description.contains("SizeZ=\"2\""));
        assert!(description.contains("PhysicalSizeX=\"0.125\""));
        assert!(description.contains("<M K=\"optical_depth_T\">14.01</M>"));
        assert!(description.contains("<M K=\"capture_id\">c-1</M>"));
        for (i, s) in slices.iter().enumerate() {
            if i > 0 {
                d.next_image().unwrap();
            }
            match d.read_image().unwrap() {
                DecodingResult::F32(v) => assert_eq!(v, s.data),
                other => panic!("not f32: {other:?}"),
            }
        }
        assert!(!d.more_images());
        // The second ImageDescription: IFD 0 holds two entries of tag 270,
        // the OME-XML first, ImageJ's after it, and no stand-in 271.
        let ifd = u32::from_le_bytes(bytes[4..8].try_into().unwrap()) as usize;
        let count = u16::from_le_bytes([bytes[ifd], bytes[ifd + 1]]) as usize;
        let tags: Vec<u16> = (0..count)
            .map(|e| u16::from_le_bytes([bytes[ifd + 2 + e * 12], bytes[ifd + 3 + e * 12]]))
            .collect();
        assert_eq!(tags.iter().filter(|&&t| t == 270).count(), 2, "{tags:?}");
        assert!(!tags.contains(&271));
        assert!(tags.windows(2).all(|w| w[0] <= w[1]), "sorted: {tags:?}");
    }

    /// The `ImageDescription` strings of IFD 0 in entry order (the `tiff`
    /// crate's decoder keeps one value per tag: the last).
    fn ifd0_descriptions(bytes: &[u8]) -> Vec<String> {
        let u16_at = |at: usize| u16::from_le_bytes([bytes[at], bytes[at + 1]]);
        let u32_at = |at: usize| u32::from_le_bytes(bytes[at..at + 4].try_into().unwrap());
        let ifd = u32_at(4) as usize;
        (0..u16_at(ifd) as usize)
            .map(|e| ifd + 2 + e * 12)
            .filter(|&at| u16_at(at) == 270)
            .map(|at| {
                let (count, offset) = (u32_at(at + 4) as usize, u32_at(at + 8) as usize);
                let text = &bytes[offset..offset + count];
                String::from_utf8_lossy(text.strip_suffix(&[0]).unwrap_or(text)).into_owned()
            })
            .collect()
    }

    #[test]
    fn unknown_scale_writes_no_unit_and_bad_input_is_refused() {
        let one = plane(2, 2, |i| i as f32);
        let slices = [&one];
        let p = Provenance::default();
        let bytes = encode_ome_stack(Path::new("s"), &slices, &[5.0], &p).unwrap();
        let text = String::from_utf8_lossy(&bytes);
        assert!(!text.contains("PhysicalSizeX"));
        assert!(!text.contains("unit=mm"));
        assert!(encode_ome_stack(Path::new("s"), &slices, &[5.0, 6.0], &p).is_err());
        assert!(encode_ome_stack(Path::new("s"), &[], &[], &p).is_err());
        let (a, b) = (plane(2, 2, |_| 0.0), plane(3, 2, |_| 0.0));
        let mixed = [&a, &b];
        assert!(encode_ome_stack(Path::new("s"), &mixed, &[1.0, 2.0], &p).is_err());
    }
}

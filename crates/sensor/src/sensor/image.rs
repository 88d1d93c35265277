use image::RgbImage;
use serde::{Deserialize, Serialize};
use std::io::Cursor;

/// Encoded formats a robot may send. Images travel as the robot's own bytes
/// and are decoded only on the server.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ImageFormat {
    Jpeg,
    Png,
}

/// Bounds on what a decoder may allocate, so a hostile image cannot exhaust memory.
#[derive(Debug, Clone, Copy)]
pub struct ImageLimits {
    /// Largest encoded size accepted, bytes.
    pub max_bytes: usize,
    pub max_width: u32,
    pub max_height: u32,
}

impl Default for ImageLimits {
    fn default() -> Self {
        Self {
            max_bytes: 8 * 1024 * 1024,
            max_width: 4096,
            max_height: 4096,
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum ImageDecodeError {
    #[error("image is empty")]
    Empty,
    #[error("image is {size} bytes, more than the {limit} allowed")]
    TooLarge { size: usize, limit: usize },
    #[error("image is neither JPEG nor PNG")]
    UnknownFormat,
    #[error("image is declared as {declared:?} but its bytes are {actual:?}")]
    FormatMismatch {
        declared: ImageFormat,
        actual: ImageFormat,
    },
    #[error("cannot decode image: {0}")]
    Decode(String),
}

fn sniff(bytes: &[u8]) -> Option<ImageFormat> {
    if bytes.starts_with(&[0xFF, 0xD8, 0xFF]) {
        Some(ImageFormat::Jpeg)
    } else if bytes.starts_with(&[0x89, b'P', b'N', b'G', 0x0D, 0x0A, 0x1A, 0x0A]) {
        Some(ImageFormat::Png)
    } else {
        None
    }
}

/// Decodes a JPEG or PNG into 8-bit RGB, enforcing `limits` before and during decoding.
/// `declared`, when given, must match the bytes' own signature.
pub fn decode_image(
    bytes: &[u8],
    declared: Option<ImageFormat>,
    limits: &ImageLimits,
) -> Result<RgbImage, ImageDecodeError> {
    if bytes.is_empty() {
        return Err(ImageDecodeError::Empty);
    }
    if bytes.len() > limits.max_bytes {
        return Err(ImageDecodeError::TooLarge {
            size: bytes.len(),
            limit: limits.max_bytes,
        });
    }
    let actual = sniff(bytes).ok_or(ImageDecodeError::UnknownFormat)?;
    if let Some(declared) = declared {
        if declared != actual {
            return Err(ImageDecodeError::FormatMismatch { declared, actual });
        }
    }
    let format = match actual {
        ImageFormat::Jpeg => return decode_jpeg_strict(bytes, limits),
        ImageFormat::Png => image::ImageFormat::Png,
    };
    let mut reader = image::ImageReader::with_format(Cursor::new(bytes), format);
    let mut l = image::Limits::default();
    l.max_image_width = Some(limits.max_width);
    l.max_image_height = Some(limits.max_height);
    l.max_alloc = Some(limits.max_width as u64 * limits.max_height as u64 * 4);
    reader.limits(l);
    let img = reader
        .decode()
        .map_err(|e| ImageDecodeError::Decode(e.to_string()))?;
    Ok(img.into_rgb8())
}

/// JPEG through zune-jpeg in strict mode: a stream that ends before the last
/// MCU (headers without scan data, a cut-off file) or holds markers where none
/// may be is an error. The lenient default (what the `image` crate uses) fills
/// the missing rows with grey and calls it a picture.
fn decode_jpeg_strict(bytes: &[u8], limits: &ImageLimits) -> Result<RgbImage, ImageDecodeError> {
    use zune_core::bytestream::ZCursor;
    use zune_core::colorspace::ColorSpace;
    use zune_core::options::DecoderOptions;
    let options = DecoderOptions::default()
        .set_strict_mode(true)
        .set_max_width(limits.max_width as usize)
        .set_max_height(limits.max_height as usize)
        .jpeg_set_out_colorspace(ColorSpace::RGB);
    let mut dec = zune_jpeg::JpegDecoder::new_with_options(ZCursor::new(bytes), options);
    let err = |e: zune_jpeg::errors::DecodeErrors| ImageDecodeError::Decode(e.to_string());
    dec.decode_headers().map_err(err)?;
    let (w, h) = dec
        .dimensions()
        .ok_or_else(|| ImageDecodeError::Decode("JPEG without a frame header".into()))?;
    let pixels = dec.decode().map_err(err)?;
    let (w, h) = (
        u32::try_from(w).map_err(|_| ImageDecodeError::Decode("JPEG too wide".into()))?,
        u32::try_from(h).map_err(|_| ImageDecodeError::Decode("JPEG too tall".into()))?,
    );
    RgbImage::from_raw(w, h, pixels).ok_or_else(|| {
        ImageDecodeError::Decode(format!("JPEG decoder gave a short buffer for {w}x{h}"))
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn png_bytes(w: u32, h: u32) -> Vec<u8> {
        let img = RgbImage::from_pixel(w, h, image::Rgb([10, 20, 30]));
        let mut out = Vec::new();
        image::DynamicImage::ImageRgb8(img)
            .write_to(&mut Cursor::new(&mut out), image::ImageFormat::Png)
            .expect("encode png");
        out
    }

    fn jpeg_bytes(w: u32, h: u32) -> Vec<u8> {
        let img = RgbImage::from_fn(w, h, |x, y| image::Rgb([(x * 9) as u8, (y * 5) as u8, 77]));
        let mut out = Vec::new();
        image::DynamicImage::ImageRgb8(img)
            .write_to(&mut Cursor::new(&mut out), image::ImageFormat::Jpeg)
            .expect("encode jpeg");
        out
    }

    /// Offset of the first byte after the SOS segment (where scan data starts).
    fn scan_data_start(b: &[u8]) -> usize {
        let sos = b.windows(2).position(|w| w == [0xFF, 0xDA]).expect("SOS");
        sos + 2 + u16::from_be_bytes([b[sos + 2], b[sos + 3]]) as usize
    }

    #[test]
    fn jpeg_decodes_and_a_truncated_one_is_an_error() {
        let l = ImageLimits::default();
        let b = jpeg_bytes(64, 48);
        let img = decode_image(&b, Some(ImageFormat::Jpeg), &l).unwrap();
        assert_eq!(img.dimensions(), (64, 48));
        let p = img.get_pixel(30, 20).0;
        assert!(
            (p[0] as i32 - 14).abs() < 24 && (p[2] as i32 - 77).abs() < 24,
            "{p:?}"
        );
        let gray = image::DynamicImage::ImageLuma8(image::GrayImage::from_pixel(
            16,
            16,
            image::Luma([200]),
        ));
        let mut g = Vec::new();
        gray.write_to(&mut Cursor::new(&mut g), image::ImageFormat::Jpeg)
            .unwrap();
        let gi = decode_image(&g, None, &l).unwrap();
        assert!(gi
            .pixels()
            .all(|p| (p.0[0] as i32 - 200).abs() < 4 && p.0[0] == p.0[2]));
        // Valid headers and no scan data at all, or only part of it.
        let start = scan_data_start(&b);
        for cut in [start, start + (b.len() - start) / 3] {
            let e = decode_image(&b[..cut], None, &l).unwrap_err();
            assert!(matches!(e, ImageDecodeError::Decode(_)), "cut {cut}: {e}");
        }
    }

    #[test]
    fn decodes_png_and_checks_format() {
        let b = png_bytes(8, 4);
        let img = decode_image(&b, Some(ImageFormat::Png), &ImageLimits::default()).unwrap();
        assert_eq!(img.dimensions(), (8, 4));
        assert_eq!(img.get_pixel(3, 2).0, [10, 20, 30]);
        assert!(matches!(
            decode_image(&b, Some(ImageFormat::Jpeg), &ImageLimits::default()),
            Err(ImageDecodeError::FormatMismatch { .. })
        ));
    }

    #[test]
    fn rejects_garbage_truncation_and_oversize() {
        let l = ImageLimits::default();
        assert!(matches!(
            decode_image(&[], None, &l),
            Err(ImageDecodeError::Empty)
        ));
        assert!(matches!(
            decode_image(b"hello world", None, &l),
            Err(ImageDecodeError::UnknownFormat)
        ));
        let b = png_bytes(16, 16);
        assert!(matches!(
            decode_image(&b[..b.len() / 2], None, &l),
            Err(ImageDecodeError::Decode(_))
        ));
        let small = ImageLimits { max_width: 8, ..l };
        assert!(decode_image(&jpeg_bytes(16, 16), None, &small).is_err());
        assert!(decode_image(&b, None, &small).is_err());
        let tiny = ImageLimits { max_bytes: 10, ..l };
        assert!(matches!(
            decode_image(&b, None, &tiny),
            Err(ImageDecodeError::TooLarge { .. })
        ));
    }
}

//! A camera frame: packed 8-bit RGB, row-major, top row first.

use super::Timestamp;

#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct Frame {
    pub width: u32,
    pub height: u32,
    pub rgb: Vec<u8>,
    /// When the frame was captured (or rendered, on the simulated rig).
    pub time: Timestamp,
}

impl Frame {
    pub fn new(width: u32, height: u32) -> Self {
        Self { width, height, rgb: vec![0; width as usize * height as usize * 3], time: Timestamp::default() }
    }

    pub fn pixel(&self, x: u32, y: u32) -> [u8; 3] {
        let i = (y as usize * self.width as usize + x as usize) * 3;
        [self.rgb[i], self.rgb[i + 1], self.rgb[i + 2]]
    }

    pub fn to_image(&self) -> image::RgbImage {
        // Width, height and buffer length agree by construction.
        image::RgbImage::from_raw(self.width, self.height, self.rgb.clone()).unwrap_or_else(|| image::RgbImage::new(self.width, self.height))
    }

    /// An image file as a frame (none if it is missing or unreadable).
    pub fn open_image(path: &std::path::Path) -> Option<Frame> {
        let img = image::open(path).ok()?.to_rgb8();
        Some(Frame { width: img.width(), height: img.height(), rgb: img.into_raw(), time: Timestamp::default() })
    }

    /// A stable 64-bit FNV-1a hash of the pixels, for determinism checks.
    pub fn content_hash(&self) -> u64 {
        let mut h: u64 = 0xcbf2_9ce4_8422_2325;
        for chunk in self.rgb.chunks(8) {
            let mut w = [0u8; 8];
            w[..chunk.len()].copy_from_slice(chunk);
            h ^= u64::from_le_bytes(w);
            h = h.wrapping_mul(0x0000_0100_0000_01b3);
        }
        h ^ ((self.width as u64) << 32 | self.height as u64)
    }
}

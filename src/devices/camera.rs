//! Camera sources behind one trait: a real camera through nokhwa (V4L2 on
//! Linux), and scripted frames for tests. Also what every source needs: the
//! centre-crop and resize to the model's input, and the frozen-camera check.

use std::collections::VecDeque;
use std::str::FromStr;
use std::time::{Duration, Instant};

use thiserror::Error;

use crate::rig::{Frame, Timestamp};

#[derive(Debug, Error)]
pub enum CameraError {
    #[error("no camera {0}; list them with `v4l2-ctl --list-devices`, or use --camera sim")]
    NotFound(String),
    #[error("camera {device}: {msg}")]
    Device { device: String, msg: String },
    #[error("'{0}' is not a camera: use sim, v4l:INDEX, v4l:NAME or file:RECORDING")]
    BadSpec(String),
}

/// Which camera: by index (`/dev/videoN`) or by (part of) its name.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Device {
    Index(u32),
    Name(String),
}

impl FromStr for Device {
    type Err = CameraError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let s = s.trim();
        if s.is_empty() {
            return Err(CameraError::BadSpec(s.into()));
        }
        Ok(match s.parse::<u32>() {
            Ok(i) => Device::Index(i),
            Err(_) => Device::Name(s.into()),
        })
    }
}

/// What the camera is asked for.
#[derive(Clone, Debug, PartialEq)]
pub struct CameraSpec {
    pub device: Device,
    pub width: u32,
    pub height: u32,
    pub fps: u32,
}

impl Default for CameraSpec {
    fn default() -> Self {
        // The paper's StreamCam: 1080p60.
        Self { device: Device::Index(0), width: 1920, height: 1080, fps: 60 }
    }
}

/// Anything that delivers frames. `next_frame` waits at most `timeout` and
/// returns None when nothing came (the caller's freeze check counts that).
pub trait CameraSource {
    fn next_frame(&mut self, timeout: Duration) -> Result<Option<Frame>, CameraError>;
    fn describe(&self) -> String;
}

impl<S: CameraSource + ?Sized> CameraSource for Box<S> {
    fn next_frame(&mut self, timeout: Duration) -> Result<Option<Frame>, CameraError> {
        (**self).next_frame(timeout)
    }
    fn describe(&self) -> String {
        (**self).describe()
    }
}

/// Scripted frames for tests: each poll hands out the next one, or nothing.
#[derive(Default)]
pub struct ScriptedCamera {
    pub frames: VecDeque<Option<Frame>>,
}

impl CameraSource for ScriptedCamera {
    fn next_frame(&mut self, _timeout: Duration) -> Result<Option<Frame>, CameraError> {
        Ok(self.frames.pop_front().flatten())
    }
    fn describe(&self) -> String {
        "scripted camera".into()
    }
}

/// The largest centred square, resized to `size` x `size` (the model sees
/// 224x224 RGB). The timestamp is kept.
pub fn centre_crop_resize(f: &Frame, size: u32) -> Frame {
    let side = f.width.min(f.height);
    if side == 0 || size == 0 {
        return Frame { time: f.time, ..Frame::new(size, size) };
    }
    let img = f.to_image();
    let x = (f.width - side) / 2;
    let y = (f.height - side) / 2;
    let crop = image::imageops::crop_imm(&img, x, y, side, side).to_image();
    let out = if side == size { crop } else { image::imageops::resize(&crop, size, size, image::imageops::FilterType::Triangle) };
    Frame { width: size, height: size, rgb: out.into_raw(), time: f.time }
}

/// What the freeze check reports.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum CameraEvent {
    /// No new frame, or only the same picture, for longer than the budget.
    Frozen { since: Duration },
    /// New pictures again.
    Live,
}

/// A camera is frozen when no frame, or only identical frames, came for
/// more than `budget` (200 ms by default).
#[derive(Clone, Debug)]
pub struct FreezeCheck {
    pub budget: Duration,
    last_new: Instant,
    last_hash: Option<u64>,
    frozen: bool,
}

impl FreezeCheck {
    pub fn new(now: Instant) -> Self {
        Self { budget: Duration::from_millis(200), last_new: now, last_hash: None, frozen: false }
    }

    /// Call with each frame (or None when a wait gave nothing).
    pub fn observe(&mut self, frame: Option<&Frame>, now: Instant) -> Option<CameraEvent> {
        if let Some(f) = frame {
            let h = f.content_hash();
            if self.last_hash != Some(h) {
                self.last_hash = Some(h);
                self.last_new = now;
                if self.frozen {
                    self.frozen = false;
                    return Some(CameraEvent::Live);
                }
            }
        }
        let since = now.saturating_duration_since(self.last_new);
        if !self.frozen && since > self.budget {
            self.frozen = true;
            tracing::warn!("camera frozen: no new picture for {} ms", since.as_millis());
            return Some(CameraEvent::Frozen { since });
        }
        None
    }

    pub fn is_frozen(&self) -> bool {
        self.frozen
    }
}

/// A real camera through nokhwa. Frames are stamped when they are taken off
/// the driver, on the session clock that started at `clock_start`.
pub struct NokhwaCamera {
    camera: nokhwa::Camera,
    name: String,
    clock_start: Instant,
}

impl NokhwaCamera {
    /// Cameras nokhwa can see: (index, name).
    pub fn list() -> Result<Vec<(String, String)>, CameraError> {
        let backend = nokhwa::native_api_backend().unwrap_or(nokhwa::utils::ApiBackend::Auto);
        let infos = nokhwa::query(backend).map_err(|e| CameraError::Device { device: "(query)".into(), msg: e.to_string() })?;
        Ok(infos.iter().map(|i| (i.index().to_string(), i.human_name())).collect())
    }

    pub fn open(spec: &CameraSpec, clock_start: Instant) -> Result<Self, CameraError> {
        use nokhwa::pixel_format::RgbFormat;
        use nokhwa::utils::{CameraFormat, CameraIndex, FrameFormat, RequestedFormat, RequestedFormatType, Resolution};
        let index = match &spec.device {
            Device::Index(i) => CameraIndex::Index(*i),
            Device::Name(n) => {
                let want = n.to_lowercase();
                let found = Self::list()?.into_iter().find(|(_, name)| name.to_lowercase().contains(&want));
                match found {
                    Some((idx, _)) => match idx.parse::<u32>() {
                        Ok(i) => CameraIndex::Index(i),
                        Err(_) => CameraIndex::String(idx),
                    },
                    None => return Err(CameraError::NotFound(format!("named '{n}'"))),
                }
            }
        };
        let label = format!("{:?}", spec.device);
        let fmt = CameraFormat::new(Resolution::new(spec.width, spec.height), FrameFormat::MJPEG, spec.fps);
        let req = RequestedFormat::new::<RgbFormat>(RequestedFormatType::Closest(fmt));
        let mut camera = nokhwa::Camera::new(index, req).map_err(|e| CameraError::Device { device: label.clone(), msg: e.to_string() })?;
        camera.open_stream().map_err(|e| CameraError::Device { device: label.clone(), msg: e.to_string() })?;
        let name = camera.info().human_name();
        Ok(Self { camera, name, clock_start })
    }
}

impl CameraSource for NokhwaCamera {
    /// Blocks until the driver has a frame (V4L2 waits for one).
    fn next_frame(&mut self, _timeout: Duration) -> Result<Option<Frame>, CameraError> {
        use nokhwa::pixel_format::RgbFormat;
        let buf = self.camera.frame().map_err(|e| CameraError::Device { device: self.name.clone(), msg: e.to_string() })?;
        let now = Instant::now();
        let img = buf.decode_image::<RgbFormat>().map_err(|e| CameraError::Device { device: self.name.clone(), msg: e.to_string() })?;
        let (width, height) = (img.width(), img.height());
        let time = Timestamp { monotonic_ns: now.saturating_duration_since(self.clock_start).as_nanos() as u64, wall_ns: Timestamp::wall_now_ns() };
        Ok(Some(Frame { width, height, rgb: img.into_raw(), time }))
    }

    fn describe(&self) -> String {
        format!("{} ({:?})", self.name, self.camera.camera_format())
    }
}

/// `--camera sim | v4l:0 | v4l:NAME | file:RECORDING`.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum CameraChoice {
    Sim,
    V4l(Device),
    File(std::path::PathBuf),
}

impl FromStr for CameraChoice {
    type Err = CameraError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        if s == "sim" {
            return Ok(CameraChoice::Sim);
        }
        if let Some(d) = s.strip_prefix("v4l:") {
            return Ok(CameraChoice::V4l(d.parse()?));
        }
        if let Some(f) = s.strip_prefix("file:").filter(|f| !f.is_empty()) {
            return Ok(CameraChoice::File(f.into()));
        }
        Err(CameraError::BadSpec(s.into()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frame(w: u32, h: u32, shade: u8) -> Frame {
        let mut f = Frame::new(w, h);
        for (i, p) in f.rgb.chunks_mut(3).enumerate() {
            let x = (i as u32) % w;
            p.copy_from_slice(&[shade, (x * 255 / w.max(1)) as u8, 0]);
        }
        f
    }

    #[test]
    fn crop_is_centred_and_resized_to_the_model_input() {
        let mut f = frame(320, 180, 10);
        f.time.monotonic_ns = 42;
        // Mark the left and right bands that the crop must cut off.
        for y in 0..180 {
            for x in (0..70).chain(250..320) {
                let i = ((y * 320 + x) * 3) as usize;
                f.rgb[i + 2] = 255;
            }
        }
        let out = centre_crop_resize(&f, 224);
        assert_eq!((out.width, out.height, out.rgb.len()), (224, 224, 224 * 224 * 3));
        assert_eq!(out.time.monotonic_ns, 42);
        assert!(out.rgb.chunks(3).all(|p| p[2] == 0), "the side bands are cropped away");
        assert_eq!(centre_crop_resize(&Frame::new(0, 0), 224).rgb.len(), 224 * 224 * 3);
    }

    #[test]
    fn frozen_after_200_ms_without_a_new_picture() {
        let t0 = Instant::now();
        let ms = |n| t0 + Duration::from_millis(n);
        let mut c = FreezeCheck::new(t0);
        let a = frame(8, 8, 1);
        let b = frame(8, 8, 2);
        assert_eq!(c.observe(Some(&a), ms(0)), None);
        // The same picture again and again counts as no picture.
        assert_eq!(c.observe(Some(&a), ms(150)), None);
        assert_eq!(c.observe(Some(&a), ms(200)), None);
        assert_eq!(c.observe(Some(&a), ms(201)), Some(CameraEvent::Frozen { since: Duration::from_millis(201) }));
        assert_eq!(c.observe(None, ms(300)), None, "reported once");
        assert_eq!(c.observe(Some(&b), ms(310)), Some(CameraEvent::Live));
        assert_eq!(c.observe(None, ms(450)), None);
        assert!(matches!(c.observe(None, ms(511)), Some(CameraEvent::Frozen { .. })));
    }

    #[test]
    fn camera_choices_parse() {
        assert_eq!("sim".parse::<CameraChoice>().unwrap(), CameraChoice::Sim);
        assert_eq!("v4l:0".parse::<CameraChoice>().unwrap(), CameraChoice::V4l(Device::Index(0)));
        assert_eq!("v4l:StreamCam".parse::<CameraChoice>().unwrap(), CameraChoice::V4l(Device::Name("StreamCam".into())));
        assert!(matches!("file:ep.mcap".parse::<CameraChoice>().unwrap(), CameraChoice::File(_)));
        let e = "usb".parse::<CameraChoice>().unwrap_err();
        assert!(e.to_string().contains("v4l:INDEX"), "{e}");
    }

    #[test]
    fn scripted_camera_feeds_the_freeze_check() {
        let t0 = Instant::now();
        let mut cam = ScriptedCamera { frames: [Some(frame(4, 4, 1)), None, None].into_iter().collect() };
        let mut c = FreezeCheck::new(t0);
        let mut events = Vec::new();
        for i in 0..3 {
            let f = cam.next_frame(Duration::from_millis(120)).unwrap();
            events.extend(c.observe(f.as_ref(), t0 + Duration::from_millis(120 * i)));
        }
        assert_eq!(events, vec![CameraEvent::Frozen { since: Duration::from_millis(240) }]);
    }

    #[test]
    #[ignore = "needs a real camera at /dev/video0"]
    fn real_camera_gives_timestamped_frames() {
        let spec = CameraSpec { width: 640, height: 480, fps: 30, ..Default::default() };
        let t0 = Instant::now();
        let mut cam = NokhwaCamera::open(&spec, t0).unwrap();
        let a = cam.next_frame(Duration::from_secs(1)).unwrap().unwrap();
        let b = cam.next_frame(Duration::from_secs(1)).unwrap().unwrap();
        assert!(b.time.monotonic_ns > a.time.monotonic_ns);
        assert_eq!(centre_crop_resize(&a, 224).width, 224);
    }
}

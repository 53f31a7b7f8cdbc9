//! Video frames of LeRobot camera streams, decoded with FFmpeg (`ffmpeg-next`).
//!
//! LeRobot stores each camera as mp4 (AV1 from libsvtav1 by default; h264/hevc also seen), often with
//! many episodes concatenated in one file: frame k of an episode is at `from_timestamp + k / fps`.
//! [`decode_frames`] seeks to the keyframe before the first requested time and decodes forward, so a
//! late episode of a long file costs one GOP plus the episode. [`encode_video`] writes small mp4s for
//! tests and synthetic datasets.

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use ff::codec::{self, threading};
use ff::format::{self, Pixel};
use ff::media::Type as MediaType;
use ff::software::scaling::{Context as Scaler, Flags as ScaleFlags};
use ff::util::error::EAGAIN;
use ff::{frame, Packet, Rational};
use ffmpeg_next as ff;

/// Decoded RGB frames (HWC, u8) of one video stream.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct VideoFrames {
    pub width: usize,
    pub height: usize,
    pub frames: Vec<Vec<u8>>,
}

/// What went wrong with a video file; every message names the file.
#[derive(Debug, thiserror::Error)]
pub enum VideoError {
    #[error("{path}: video file not found")]
    Missing { path: String },
    #[error("{path}: FFmpeg could not be initialised: {reason}")]
    Init { path: String, reason: String },
    #[error("{path}: not a readable video file (unknown container, or truncated/corrupt): {reason}")]
    Unreadable { path: String, reason: String },
    #[error("{path}: the file has no video stream")]
    NoVideoStream { path: String },
    #[error(
        "{path}: no FFmpeg decoder for codec {codec}; install one (for AV1: libdav1d, Debian package \
         libdav1d6, or an FFmpeg built with AV1 support)"
    )]
    DecoderUnavailable { path: String, codec: String },
    #[error("{path}: FFmpeg encoder {codec:?} is not available in this FFmpeg build")]
    EncoderUnavailable { path: String, codec: String },
    #[error("{path}: decoding failed (truncated or corrupt video): {reason}")]
    Corrupt { path: String, reason: String },
    #[error(
        "{path}: no frame within {tolerance_s} s of timestamp {timestamp} s (nearest frame: {}); the \
         timestamp may lie past the end of the video (truncated file?) or off its frame times",
        nearest_text(.nearest)
    )]
    TimestampNotFound { path: String, timestamp: f64, nearest: Option<f64>, tolerance_s: f64 },
    #[error("{path}: invalid request: {reason}")]
    InvalidInput { path: String, reason: String },
    #[error("{path}: encoding with {codec} failed: {reason}")]
    Encode { path: String, codec: String, reason: String },
    #[error("{path}: {error}")]
    Io { path: String, error: std::io::Error },
}

fn nearest_text(nearest: &Option<f64>) -> String {
    match nearest {
        Some(t) => format!("{t} s"),
        None => "none (no frame decoded)".to_string(),
    }
}

/// AV1 encoders in order of preference for [`encode_video`] in tests (libaom-av1 first: SVT-AV1
/// rejects frames smaller than 64x64).
pub const AV1_ENCODERS: [&str; 3] = ["libaom-av1", "libsvtav1", "librav1e"];

/// Fallback encoders when this FFmpeg has no AV1 encoder.
pub const FALLBACK_ENCODERS: [&str; 2] = ["libx264", "mpeg4"];

static INIT: OnceLock<Result<(), String>> = OnceLock::new();

fn init() -> &'static Result<(), String> {
    INIT.get_or_init(|| {
        ff::init().map_err(|e| e.to_string())?;
        ff::util::log::set_level(ff::util::log::Level::Error);
        Ok(())
    })
}

/// Whether FFmpeg was initialised fine (initialises it, once, with its logging quietened to errors).
pub fn ffmpeg_ready() -> bool {
    init().is_ok()
}

fn ensure_init(path: &str) -> Result<(), VideoError> {
    init()
        .as_ref()
        .map_err(|reason| VideoError::Init { path: path.to_string(), reason: reason.clone() })
        .copied()
}

/// Whether this FFmpeg has an encoder of that name.
pub fn has_encoder(name: &str) -> bool {
    ffmpeg_ready() && ff::encoder::find_by_name(name).is_some()
}

/// The encoder tests should use: the first available of [`AV1_ENCODERS`], else of [`FALLBACK_ENCODERS`].
pub fn test_encoder() -> Option<&'static str> {
    AV1_ENCODERS.into_iter().chain(FALLBACK_ENCODERS).find(|name| has_encoder(name))
}

/// Decodes the frames whose presentation timestamps (seconds) are nearest to each of `timestamps`
/// (sorted ascending), from the video stream of `path`; each must lie within `tolerance_s` of a frame.
pub fn decode_frames(path: &Path, timestamps: &[f64], tolerance_s: f64) -> Result<VideoFrames, VideoError> {
    decode_as(path, timestamps, tolerance_s, Output::Rgb)
}

/// 12-bit codes (0 … 4095, row-major) of single-channel frames: a LeRobot depth video's
/// quantised depth (HEVC Main 12, `gray12le`).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct CodeFrames {
    pub width: usize,
    pub height: usize,
    pub frames: Vec<Vec<u16>>,
}

/// [`decode_frames`] for a 12-bit video (a LeRobot depth video): the luma plane's codes as
/// stored, without conversion (a conversion to 16 bits would rescale them). A video of another
/// pixel format is refused, naming it.
pub fn decode_codes(path: &Path, timestamps: &[f64], tolerance_s: f64) -> Result<CodeFrames, VideoError> {
    let VideoFrames { width, height, frames } = decode_as(path, timestamps, tolerance_s, Output::Codes12)?;
    let frames = frames
        .iter()
        .map(|b| b.chunks_exact(2).map(|c| u16::from_le_bytes([c[0], c[1]])).collect())
        .collect();
    Ok(CodeFrames { width, height, frames })
}

/// What a decode returns per frame: RGB bytes, or the 12-bit codes of plane 0 as
/// little-endian u16 bytes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Output {
    Rgb,
    Codes12,
}

/// How much earlier than the first timestamp a second seek lands, when the first one's
/// decoding started past it (an open GOP).
const OPEN_GOP_BACKOFF_S: f64 = 1.0;

/// The decoded pixel formats whose plane 0 holds 12-bit codes (little-endian u16).
const CODE12_FORMATS: [Pixel; 4] =
    [Pixel::GRAY12LE, Pixel::YUV420P12LE, Pixel::YUV422P12LE, Pixel::YUV444P12LE];

fn decode_as(
    path: &Path,
    timestamps: &[f64],
    tolerance_s: f64,
    output: Output,
) -> Result<VideoFrames, VideoError> {
    let name = path.display().to_string();
    ensure_init(&name)?;
    let invalid = |reason: String| VideoError::InvalidInput { path: name.clone(), reason };
    if !(tolerance_s.is_finite() && tolerance_s >= 0.0) {
        return Err(invalid(format!("tolerance {tolerance_s} s is not a finite non-negative number")));
    }
    if let Some(t) = timestamps.iter().find(|t| !t.is_finite()) {
        return Err(invalid(format!("timestamp {t} is not finite")));
    }
    if let Some(w) = timestamps.windows(2).find(|w| w[1] < w[0]) {
        return Err(invalid(format!("timestamps not sorted ascending ({} after {})", w[1], w[0])));
    }
    if !path.exists() {
        return Err(VideoError::Missing { path: name });
    }
    let mut input = open_input(path, &name)?;
    let (index, params, time_base, fps) = {
        let stream =
            input.streams().best(MediaType::Video).ok_or(VideoError::NoVideoStream { path: name.clone() })?;
        let rate = stream.avg_frame_rate();
        let fps = (rate.numerator() > 0 && rate.denominator() > 0).then(|| f64::from(rate));
        (stream.index(), stream.parameters(), stream.time_base(), fps)
    };
    let decoder_codec = find_decoder(params.id(), &name)?;
    let mut pass = Pass { input: &mut input, index, params, decoder_codec, time_base, path: &name, output };
    if timestamps.is_empty() {
        let decoder = pass.open_decoder()?;
        let (width, height) = (decoder.width() as usize, decoder.height() as usize);
        return Ok(VideoFrames { width, height, frames: Vec::new() });
    }
    // Seek to the last keyframe at or before this time: the nearest frame to the first timestamp
    // cannot lie before it (half a frame interval past the timestamp at most, for constant frame rate).
    let first = timestamps[0];
    let slack = fps.map_or(0.0, |fps| tolerance_s.min(0.49 / fps));
    let seek_to = (first + slack > 0.0).then_some(first + slack);
    let landed_past = |r: &Result<VideoFrames, Missed>| matches!(r, Err(Missed { first_time: Some(t0), .. }) if *t0 > first + tolerance_s);
    let result = pass.run(timestamps, tolerance_s, seek_to);
    if seek_to.is_none() || !landed_past(&result) {
        return result.map_err(|m| m.error);
    }
    // The first frame decoded after the seek lies past the first timestamp. In an open-GOP
    // stream (HEVC's CRA keyframes, as x265 writes them by default: LeRobot's depth videos)
    // the decoder shows no frame of the GOP it starts in, so a seek a second earlier finds it;
    // a bad index needs the file's start.
    let earlier = first + slack - OPEN_GOP_BACKOFF_S;
    if earlier > 0.0 {
        let result = pass.run(timestamps, tolerance_s, Some(earlier));
        if !landed_past(&result) {
            return result.map_err(|m| m.error);
        }
    }
    pass.run(timestamps, tolerance_s, None).map_err(|m| m.error)
}

fn open_input(path: &Path, name: &str) -> Result<format::context::Input, VideoError> {
    format::input(path).map_err(|e| match e {
        ff::Error::Other { errno } if errno == ff::util::error::ENOENT => {
            VideoError::Missing { path: name.to_string() }
        }
        e => VideoError::Unreadable { path: name.to_string(), reason: e.to_string() },
    })
}

/// The decoder for a codec; for AV1 a software one (FFmpeg's native `av1` needs hardware).
fn find_decoder(id: codec::Id, name: &str) -> Result<ff::Codec, VideoError> {
    let found = if id == codec::Id::AV1 {
        ["libdav1d", "libaom-av1"].into_iter().find_map(ff::decoder::find_by_name)
    } else {
        ff::decoder::find(id)
    };
    found.ok_or_else(|| VideoError::DecoderUnavailable {
        path: name.to_string(),
        codec: id.name().to_string(),
    })
}

/// A decoding pass over one stream; owns nothing but borrows the opened file.
struct Pass<'a> {
    input: &'a mut format::context::Input,
    index: usize,
    params: codec::Parameters,
    decoder_codec: ff::Codec,
    time_base: Rational,
    path: &'a str,
    output: Output,
}

/// A failed pass, with the time of the first frame it decoded (to detect a bad seek).
struct Missed {
    error: VideoError,
    first_time: Option<f64>,
}

impl Pass<'_> {
    fn corrupt(&self, what: &str, e: ff::Error) -> VideoError {
        VideoError::Corrupt { path: self.path.to_string(), reason: format!("{what}: {e}") }
    }

    fn open_decoder(&self) -> Result<ff::decoder::Video, VideoError> {
        let mut ctx = codec::context::Context::from_parameters(self.params.clone())
            .map_err(|e| self.corrupt("reading codec parameters", e))?;
        // One thread per decoder: data loaders decode many files in parallel.
        ctx.set_threading(threading::Config { kind: threading::Type::Frame, count: 1, ..Default::default() });
        ctx.decoder()
            .open_as(self.decoder_codec)
            .and_then(|d| d.video())
            .map_err(|e| self.corrupt(&format!("opening decoder {}", self.decoder_codec.name()), e))
    }

    fn run(
        &mut self,
        timestamps: &[f64],
        tolerance_s: f64,
        seek_to: Option<f64>,
    ) -> Result<VideoFrames, Missed> {
        let missed = |error| Missed { error, first_time: None };
        // Seeking fails on some files; decoding then starts where the file is read now.
        let _ = match seek_to {
            Some(t) => {
                let ts = (t * f64::from(ff::ffi::AV_TIME_BASE)).floor() as i64;
                // `..ts` is passed as FFmpeg's inclusive max_ts: the last keyframe at or before ts.
                self.input.seek(ts, ..ts)
            }
            None => self.input.seek(i64::MIN, ..),
        };
        let mut decoder = self.open_decoder().map_err(missed)?;
        let mut matcher = Matcher::new(timestamps, tolerance_s, self.path, self.output);
        let mut packet = Packet::empty();
        let mut eof = false;
        while !matcher.done() {
            if !eof {
                match packet.read(self.input) {
                    Ok(()) if packet.stream() != self.index => continue,
                    Ok(()) => {
                        decoder.send_packet(&packet).map_err(|e| self.fail(&matcher, "decoding", e))?;
                    }
                    Err(ff::Error::Eof) => {
                        eof = true;
                        // Ignore an error here: draining below reports what is left.
                        let _ = decoder.send_eof();
                    }
                    Err(e) => return Err(self.fail(&matcher, "reading packets", e)),
                }
            }
            loop {
                match decoder.receive_frame(&mut matcher.cur) {
                    Ok(()) => {
                        let Some(t) = matcher.cur.timestamp().map(|ts| ts as f64 * f64::from(self.time_base))
                        else {
                            continue;
                        };
                        matcher.offer(t).map_err(|e| Missed { error: e, first_time: matcher.first_time })?;
                    }
                    Err(ff::Error::Other { errno }) if errno == EAGAIN && !eof => break,
                    Err(ff::Error::Other { errno }) if errno == EAGAIN => {
                        matcher.finish().map_err(|e| Missed { error: e, first_time: matcher.first_time })?;
                        break;
                    }
                    Err(ff::Error::Eof) => {
                        matcher.finish().map_err(|e| Missed { error: e, first_time: matcher.first_time })?;
                        break;
                    }
                    Err(e) => return Err(self.fail(&matcher, "decoding", e)),
                }
                if matcher.done() {
                    break;
                }
            }
        }
        Ok(matcher.into_frames())
    }

    fn fail(&self, matcher: &Matcher, what: &str, e: ff::Error) -> Missed {
        Missed { error: self.corrupt(what, e), first_time: matcher.first_time }
    }
}

/// Matches decoded frames (in presentation order) to the requested timestamps.
struct Matcher<'a> {
    timestamps: &'a [f64],
    tolerance_s: f64,
    path: &'a str,
    next: usize,
    /// The frame just received, and the one before it with its time.
    cur: frame::Video,
    prev: frame::Video,
    prev_time: Option<f64>,
    first_time: Option<f64>,
    /// The time and RGB bytes of the last frame converted, reused for repeated timestamps.
    last: Option<(f64, Vec<u8>)>,
    scaler: Option<Scaler>,
    rgb: frame::Video,
    size: Option<(usize, usize)>,
    frames: Vec<Vec<u8>>,
    output: Output,
}

impl<'a> Matcher<'a> {
    fn new(timestamps: &'a [f64], tolerance_s: f64, path: &'a str, output: Output) -> Self {
        Matcher {
            timestamps,
            tolerance_s,
            path,
            output,
            next: 0,
            cur: frame::Video::empty(),
            prev: frame::Video::empty(),
            prev_time: None,
            first_time: None,
            last: None,
            scaler: None,
            rgb: frame::Video::empty(),
            size: None,
            frames: Vec::with_capacity(timestamps.len()),
        }
    }

    fn done(&self) -> bool {
        self.next == self.timestamps.len()
    }

    /// Takes the frame in `cur`, at time `t`: resolves every request at or before `t`.
    fn offer(&mut self, t: f64) -> Result<(), VideoError> {
        #[cfg(test)]
        tests::DECODED.with(|n| n.set(n.get() + 1));
        self.first_time.get_or_insert(t);
        while let Some(&ts) = self.timestamps.get(self.next) {
            if ts > t {
                break;
            }
            match self.prev_time {
                Some(p) if ts - p <= t - ts => self.take(ts, true, p)?,
                _ => self.take(ts, false, t)?,
            }
        }
        std::mem::swap(&mut self.cur, &mut self.prev);
        self.prev_time = Some(t);
        Ok(())
    }

    /// At the end of the stream: the last frame is the nearest to every request left.
    fn finish(&mut self) -> Result<(), VideoError> {
        while let Some(&ts) = self.timestamps.get(self.next) {
            match self.prev_time {
                Some(p) => self.take(ts, true, p)?,
                None => return Err(self.not_found(ts, None)),
            }
        }
        Ok(())
    }

    fn not_found(&self, timestamp: f64, nearest: Option<f64>) -> VideoError {
        let path = self.path.to_string();
        VideoError::TimestampNotFound { path, timestamp, nearest, tolerance_s: self.tolerance_s }
    }

    fn take(&mut self, ts: f64, use_prev: bool, t: f64) -> Result<(), VideoError> {
        if (t - ts).abs() > self.tolerance_s {
            return Err(self.not_found(ts, Some(t)));
        }
        let bytes = match &self.last {
            Some((lt, bytes)) if *lt == t => bytes.clone(),
            _ => {
                let bytes = match self.output {
                    Output::Rgb => self.convert_rgb(use_prev)?,
                    Output::Codes12 => self.codes12(use_prev)?,
                };
                self.last = Some((t, bytes.clone()));
                bytes
            }
        };
        self.frames.push(bytes);
        self.next += 1;
        Ok(())
    }

    /// The width, height and format of the frame taken, checked: not empty, and of the size of
    /// the frames before it.
    fn checked_frame(&mut self, use_prev: bool) -> Result<(u32, u32, Pixel), VideoError> {
        let src = if use_prev { &self.prev } else { &self.cur };
        let (w, h, fmt) = (src.width(), src.height(), src.format());
        let corrupt = |reason: String| VideoError::Corrupt { path: self.path.to_string(), reason };
        if w == 0 || h == 0 || fmt == Pixel::None {
            return Err(corrupt(format!("decoded an empty frame ({w}x{h}, {fmt:?})")));
        }
        match self.size {
            Some(size) if size != (w as usize, h as usize) => {
                return Err(corrupt(format!("frame size changed from {}x{} to {w}x{h}", size.0, size.1)));
            }
            _ => self.size = Some((w as usize, h as usize)),
        }
        Ok((w, h, fmt))
    }

    /// Plane 0 of a 12-bit frame, row by row, as little-endian u16 bytes.
    fn codes12(&mut self, use_prev: bool) -> Result<Vec<u8>, VideoError> {
        let (w, h, fmt) = self.checked_frame(use_prev)?;
        if !CODE12_FORMATS.contains(&fmt) {
            return Err(VideoError::Corrupt {
                path: self.path.to_string(),
                reason: format!(
                    "decoded {fmt:?} frames; a depth video holds 12-bit codes (gray12le, as LeRobot records depth)"
                ),
            });
        }
        let src = if use_prev { &self.prev } else { &self.cur };
        let (row, stride, data) = (w as usize * 2, src.stride(0), src.data(0));
        let mut out = Vec::with_capacity(row * h as usize);
        for y in 0..h as usize {
            out.extend_from_slice(&data[y * stride..y * stride + row]);
        }
        Ok(out)
    }

    fn convert_rgb(&mut self, use_prev: bool) -> Result<Vec<u8>, VideoError> {
        let (w, h, fmt) = self.checked_frame(use_prev)?;
        let corrupt = |reason: String| VideoError::Corrupt { path: self.path.to_string(), reason };
        let stale = self.scaler.as_ref().is_none_or(|s| {
            let i = s.input();
            (i.format, i.width, i.height) != (fmt, w, h)
        });
        if stale {
            let scaler = Scaler::get(fmt, w, h, Pixel::RGB24, w, h, ScaleFlags::BILINEAR)
                .map_err(|e| corrupt(format!("no conversion from {fmt:?} to RGB: {e}")))?;
            self.scaler = Some(scaler);
        }
        let src = if use_prev { &self.prev } else { &self.cur };
        if let Some(scaler) = self.scaler.as_mut() {
            scaler.run(src, &mut self.rgb).map_err(|e| corrupt(format!("converting to RGB: {e}")))?;
        }
        let (row, stride) = (w as usize * 3, self.rgb.stride(0));
        let data = self.rgb.data(0);
        let mut out = Vec::with_capacity(row * h as usize);
        for y in 0..h as usize {
            out.extend_from_slice(&data[y * stride..y * stride + row]);
        }
        Ok(out)
    }

    fn into_frames(self) -> VideoFrames {
        let (width, height) = self.size.unwrap_or((0, 0));
        VideoFrames { width, height, frames: self.frames }
    }
}

/// Writes an mp4 of RGB HWC u8 `frames` at `fps` with the named FFmpeg encoder (e.g. "libaom-av1";
/// see [`test_encoder`]), in yuv420p with a keyframe every 2 frames as LeRobot does, at high quality
/// (mean error about 2/255). Writes `<name>.<pid>.tmp.mp4` beside `path`, then renames it. SVT-AV1
/// prints its own banner to stderr (`SVT_LOG=1` quietens it) and needs frames of at least 64x64.
pub fn encode_video(
    path: &Path,
    width: usize,
    height: usize,
    fps: u32,
    frames: &[Vec<u8>],
    codec: &str,
) -> Result<(), VideoError> {
    let encoder_codec = checked_encoder(path, width, height, fps, codec)?;
    let invalid = |reason: String| VideoError::InvalidInput { path: path.display().to_string(), reason };
    if let Some((i, f)) = frames.iter().enumerate().find(|(_, f)| f.len() != width * height * 3) {
        return Err(invalid(format!("frame {i} has {} bytes, expected {width}x{height}x3", f.len())));
    }
    write_atomic(path, width, height, fps, Frames::Rgb(frames), encoder_codec)
}

/// The named video encoder, after checking the frame size and rate an mp4 of `path` is asked
/// for (FFmpeg initialised first).
fn checked_encoder(
    path: &Path,
    width: usize,
    height: usize,
    fps: u32,
    codec: &str,
) -> Result<ff::Codec, VideoError> {
    let name = path.display().to_string();
    ensure_init(&name)?;
    let invalid = |reason: String| VideoError::InvalidInput { path: name.clone(), reason };
    if width == 0 || height == 0 || width > 16384 || height > 16384 {
        return Err(invalid(format!("frame size {width}x{height} is out of range")));
    }
    if fps == 0 {
        return Err(invalid("fps must be positive".to_string()));
    }
    ff::encoder::find_by_name(codec)
        .filter(|c| c.is_encoder() && c.medium() == MediaType::Video)
        .ok_or_else(|| VideoError::EncoderUnavailable { path: name.clone(), codec: codec.to_string() })
}

/// Writes an mp4 of 12-bit codes (0 … 4095, row-major per frame) in `gray12le`, losslessly, as
/// LeRobot (0.6 and later) records a depth camera: HEVC Main 12 through `libx265` with
/// `lossless=1` (the codec named; see [`encode_video`] for the file handling). For tests and
/// generated datasets.
pub fn encode_codes(
    path: &Path,
    width: usize,
    height: usize,
    fps: u32,
    frames: &[Vec<u16>],
    codec: &str,
) -> Result<(), VideoError> {
    let encoder_codec = checked_encoder(path, width, height, fps, codec)?;
    let invalid = |reason: String| VideoError::InvalidInput { path: path.display().to_string(), reason };
    if let Some((i, f)) = frames.iter().enumerate().find(|(_, f)| f.len() != width * height) {
        return Err(invalid(format!("frame {i} has {} codes, expected {width}x{height}", f.len())));
    }
    if let Some(c) = frames.iter().flatten().find(|c| **c > 4095) {
        return Err(invalid(format!("code {c} does not fit in 12 bits")));
    }
    write_atomic(path, width, height, fps, Frames::Codes12(frames), encoder_codec)
}

/// What [`write_mp4`] encodes.
#[derive(Clone, Copy)]
enum Frames<'a> {
    /// RGB HWC u8, encoded as yuv420p.
    Rgb(&'a [Vec<u8>]),
    /// 12-bit codes, encoded losslessly as gray12le.
    Codes12(&'a [Vec<u16>]),
}

/// Writes `<name>.<pid>.tmp.mp4` beside `path`, then renames it into place.
fn write_atomic(
    path: &Path,
    width: usize,
    height: usize,
    fps: u32,
    frames: Frames<'_>,
    encoder_codec: ff::Codec,
) -> Result<(), VideoError> {
    let name = path.display().to_string();
    let codec = encoder_codec.name().to_string();
    let file_name = path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    let tmp: PathBuf = path.with_file_name(format!("{file_name}.{}.tmp.mp4", std::process::id()));
    let result = write_mp4(&tmp, width as u32, height as u32, fps, frames, encoder_codec)
        .map_err(|e| VideoError::Encode { path: name.clone(), codec, reason: e.to_string() });
    let result = result
        .and_then(|()| std::fs::rename(&tmp, path).map_err(|error| VideoError::Io { path: name, error }));
    if result.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    result
}

/// FFmpeg's `FF_QP2LAMBDA`, to express a quantiser as `global_quality`.
const QP2LAMBDA: i32 = 118;

fn write_mp4(
    tmp: &Path,
    width: u32,
    height: u32,
    fps: u32,
    frames: Frames<'_>,
    encoder_codec: ff::Codec,
) -> Result<(), ff::Error> {
    let mut output = format::output_as(tmp, "mp4")?;
    let codes = matches!(frames, Frames::Codes12(_));
    let global_header = output.format().flags().contains(format::Flags::GLOBAL_HEADER);
    let time_base = Rational::new(1, fps as i32);
    let mut enc = codec::context::Context::new_with_codec(encoder_codec).encoder().video()?;
    enc.set_width(width);
    enc.set_height(height);
    enc.set_format(if codes { Pixel::GRAY12LE } else { Pixel::YUV420P });
    enc.set_time_base(time_base);
    enc.set_frame_rate(Some(Rational::new(fps as i32, 1)));
    enc.set_gop(2);
    let mut flags = codec::Flags::empty();
    if global_header {
        flags |= codec::Flags::GLOBAL_HEADER;
    }
    let mut options = ff::Dictionary::new();
    match encoder_codec.name() {
        "libaom-av1" => {
            options.set("crf", "12");
            options.set("cpu-used", "8");
            options.set("row-mt", "1");
        }
        "libsvtav1" => {
            options.set("crf", "15");
            options.set("preset", "10");
            // Closed-GOP (IDR) keyframes: otherwise only the first packet is marked as a keyframe, and
            // every seek lands at the start of the file.
            options.set("svtav1-params", "irefresh-type=2");
        }
        "librav1e" => {
            options.set("qp", "40");
            options.set("speed", "10");
        }
        "libx264" => {
            options.set("crf", "12");
            options.set("preset", "veryfast");
        }
        "libx265" if codes => {
            options.set("preset", "veryfast");
            options.set("x265-params", "lossless=1:log-level=error");
        }
        "libx265" => {
            options.set("crf", "12");
            options.set("preset", "veryfast");
            options.set("x265-params", "log-level=error");
        }
        "mpeg4" => {
            flags |= codec::Flags::QSCALE;
            enc.set_global_quality(2 * QP2LAMBDA);
        }
        _ => {}
    }
    enc.set_flags(flags);
    let mut enc = enc.open_as_with(encoder_codec, options)?;
    let stream_index = {
        let mut stream = output.add_stream(encoder_codec)?;
        stream.set_parameters(&enc);
        stream.set_time_base(time_base);
        stream.set_avg_frame_rate(Rational::new(fps as i32, 1));
        stream.index()
    };
    output.write_header()?;
    let stream_time_base = output.stream(stream_index).map_or(time_base, |s| s.time_base());

    let mut packet = Packet::empty();
    let mut drain = |enc: &mut ff::encoder::Video, output: &mut format::context::Output| loop {
        match enc.receive_packet(&mut packet) {
            Ok(()) => {
                packet.set_stream(stream_index);
                packet.rescale_ts(time_base, stream_time_base);
                packet.write_interleaved(output)?;
            }
            Err(ff::Error::Other { errno }) if errno == EAGAIN => return Ok(()),
            Err(ff::Error::Eof) => return Ok(()),
            Err(e) => return Err(e),
        }
    };
    match frames {
        Frames::Rgb(frames) => {
            let mut scaler = Scaler::get(
                Pixel::RGB24,
                width,
                height,
                Pixel::YUV420P,
                width,
                height,
                ScaleFlags::BILINEAR,
            )?;
            let mut rgb = frame::Video::new(Pixel::RGB24, width, height);
            let row = width as usize * 3;
            for (i, pixels) in frames.iter().enumerate() {
                let stride = rgb.stride(0);
                let data = rgb.data_mut(0);
                for (y, src) in pixels.chunks_exact(row).enumerate() {
                    data[y * stride..y * stride + row].copy_from_slice(src);
                }
                // A fresh frame each time: the encoder may keep a reference to the last one.
                let mut yuv = frame::Video::empty();
                scaler.run(&rgb, &mut yuv)?;
                yuv.set_pts(Some(i as i64));
                enc.send_frame(&yuv)?;
                drain(&mut enc, &mut output)?;
            }
        }
        Frames::Codes12(frames) => {
            let row = width as usize;
            for (i, codes) in frames.iter().enumerate() {
                let mut gray = frame::Video::new(Pixel::GRAY12LE, width, height);
                let stride = gray.stride(0);
                let data = gray.data_mut(0);
                for (y, src) in codes.chunks_exact(row).enumerate() {
                    for (x, c) in src.iter().enumerate() {
                        data[y * stride + 2 * x..y * stride + 2 * x + 2].copy_from_slice(&c.to_le_bytes());
                    }
                }
                gray.set_pts(Some(i as i64));
                enc.send_frame(&gray)?;
                drain(&mut enc, &mut output)?;
            }
        }
    }
    enc.send_eof()?;
    drain(&mut enc, &mut output)?;
    output.write_trailer()?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    thread_local! {
        /// Frames this thread's decoders have output.
        pub(super) static DECODED: std::cell::Cell<usize> = const { std::cell::Cell::new(0) };
    }

    const W: usize = 64;
    const H: usize = 48;
    const SQUARE: usize = 12;

    /// A grey gradient with a bright square whose left edge moves 4 pixels a frame.
    fn moving_square(k: usize) -> Vec<u8> {
        let mut img = vec![0u8; W * H * 3];
        for y in 0..H {
            for x in 0..W {
                let p = (y * W + x) * 3;
                let inside = (4 * k..4 * k + SQUARE).contains(&x) && (18..18 + SQUARE).contains(&y);
                let px = if inside { [240, 40, 40] } else { [(x * 2) as u8, (y * 3) as u8, 100] };
                img[p..p + 3].copy_from_slice(&px);
            }
        }
        img
    }

    /// A unique path in the temp dir.
    fn temp_path(tag: &str) -> PathBuf {
        use std::sync::atomic::{AtomicUsize, Ordering};
        static N: AtomicUsize = AtomicUsize::new(0);
        let n = N.fetch_add(1, Ordering::Relaxed);
        std::env::temp_dir().join(format!("gaussvla-video-{}-{n}-{tag}", std::process::id()))
    }

    /// Writes the 12-frame, 10 fps test video and returns its path and frames.
    fn test_video(tag: &str) -> (PathBuf, Vec<Vec<u8>>) {
        let codec = test_encoder().expect("FFmpeg has no AV1, h264 or mpeg4 encoder");
        let frames: Vec<Vec<u8>> = (0..12).map(moving_square).collect();
        let path = temp_path(&format!("{tag}.mp4"));
        encode_video(&path, W, H, 10, &frames, codec).unwrap();
        (path, frames)
    }

    fn mean_abs_diff(a: &[u8], b: &[u8]) -> f64 {
        a.iter().zip(b).map(|(&x, &y)| (f64::from(x) - f64::from(y)).abs()).sum::<f64>() / a.len() as f64
    }

    /// The mean x of the red square's pixels.
    fn square_x(img: &[u8]) -> f64 {
        let xs: Vec<usize> = (0..W * H)
            .filter(|&i| img[i * 3] > 180 && img[i * 3 + 1] < 110 && img[i * 3 + 2] < 110)
            .map(|i| i % W)
            .collect();
        xs.iter().sum::<usize>() as f64 / xs.len().max(1) as f64
    }

    #[test]
    fn twelve_bit_codes_round_trip_exactly_as_lerobot_stores_depth() {
        assert!(has_encoder("libx265"), "FFmpeg has no libx265 (Debian's libavcodec links it)");
        // Every code of 12 bits somewhere, moving from frame to frame.
        let frames: Vec<Vec<u16>> =
            (0..6).map(|k| (0..W * H).map(|i| ((i * 37 + k * 411) % 4096) as u16).collect()).collect();
        let path = temp_path("codes.mp4");
        encode_codes(&path, W, H, 10, &frames, "libx265").unwrap();
        let got = decode_codes(&path, &[0.0, 0.2, 0.5], 1e-4).unwrap();
        assert_eq!((got.width, got.height), (W, H));
        assert_eq!(got.frames, vec![frames[0].clone(), frames[2].clone(), frames[5].clone()], "lossless");
        // An RGB video is not a depth video.
        let (rgb, _) = test_video("not-codes");
        let e = decode_codes(&rgb, &[0.0], 1e-4).unwrap_err().to_string();
        assert!(e.contains("a depth video holds 12-bit codes"), "{e}");
        assert!(encode_codes(&path, W, H, 10, &[vec![4096; W * H]], "libx265").is_err());
        // x265's open GOPs: after a seek the decoder shows nothing of the GOP it lands in, so a
        // B-frame is found by a second seek a second earlier, not by decoding from the start.
        let frame = |k: usize| (0..W * H).map(|i| ((i * 37 + k * 411) % 4096) as u16).collect::<Vec<_>>();
        encode_codes(&path, W, H, 10, &(0..120).map(frame).collect::<Vec<_>>(), "libx265").unwrap();
        DECODED.with(|n| n.set(0));
        assert_eq!(decode_codes(&path, &[10.1], 1e-4).unwrap().frames, vec![frame(101)]);
        let decoded = DECODED.with(|n| n.get());
        assert!(decoded < 30, "{decoded} frames decoded for frame 101");
        let _ = std::fs::remove_file(&path);
        let _ = std::fs::remove_file(&rgb);
    }

    #[test]
    fn a_depth_video_made_by_lerobots_encoder_path_reads_exactly() {
        // python/fixtures/make_depth_video.py: PyAV's libx265 with LeRobot 0.6's depth options
        // (gray12le, lossless, a keyframe every 2 frames; I, P and B frames), 12 frames of
        // 32 × 24 at 30 fps.
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/lerobot-depth.mp4");
        let codes = |k: usize| {
            (0..24 * 32)
                .map(|i| ((97 * (i % 32) + 31 * (i / 32) + 257 * k) % 4096) as u16)
                .collect::<Vec<_>>()
        };
        // Each frame alone (after a seek), and all of them in one pass.
        for k in [0, 1, 5, 7, 10, 11] {
            let got = decode_codes(&path, &[k as f64 / 30.0], 1e-4).unwrap();
            assert_eq!((got.width, got.height), (32, 24));
            assert!(got.frames[0] == codes(k), "frame {k}");
        }
        let all: Vec<f64> = (0..12).map(|k| k as f64 / 30.0).collect();
        assert_eq!(decode_codes(&path, &all, 1e-4).unwrap().frames, (0..12).map(codes).collect::<Vec<_>>());
    }

    #[test]
    fn decodes_the_requested_frames() {
        assert!(ffmpeg_ready());
        let (path, frames) = test_video("decode");
        let got = decode_frames(&path, &[0.3, 0.4, 0.5], 1e-4).unwrap();
        assert_eq!((got.width, got.height, got.frames.len()), (W, H, 3));
        for (k, frame) in (3..6).zip(&got.frames) {
            let diff = mean_abs_diff(frame, &frames[k]);
            assert!(diff < 8.0, "frame {k}: mean abs diff {diff}");
            let want = (4 * k) as f64 + (SQUARE - 1) as f64 / 2.0;
            let x = square_x(frame);
            assert!((x - want).abs() < 1.0, "frame {k}: square at x {x}, want {want}");
        }
        // From the start, repeated timestamps, and the last frame.
        let got = decode_frames(&path, &[0.0, 0.0, 1.1], 1e-4).unwrap();
        assert_eq!(got.frames.len(), 3);
        assert_eq!(got.frames[0], got.frames[1]);
        assert!(mean_abs_diff(&got.frames[2], &frames[11]) < 8.0);
        assert!(decode_frames(&path, &[], 1e-4).unwrap().frames.is_empty());
        std::fs::remove_file(&path).unwrap();
    }

    #[test]
    fn rewinds_after_a_seek_past_the_request() {
        let (path, frames) = test_video("rewind");
        let name = path.display().to_string();
        let mut input = open_input(&path, &name).unwrap();
        let (index, params, time_base) = {
            let stream = input.streams().best(MediaType::Video).unwrap();
            (stream.index(), stream.parameters(), stream.time_base())
        };
        let decoder_codec = find_decoder(params.id(), &name).unwrap();
        let mut pass = Pass {
            input: &mut input,
            index,
            params,
            decoder_codec,
            time_base,
            path: &name,
            output: Output::Rgb,
        };
        // A seek past the request misses it, and tells where decoding started.
        match pass.run(&[0.2], 1e-4, Some(0.8)) {
            Err(Missed { error: VideoError::TimestampNotFound { .. }, first_time: Some(t0) }) => {
                assert!(t0 > 0.5, "decoding started at {t0}")
            }
            other => panic!("expected a miss, got {:?}", other.map_err(|m| m.error)),
        }
        let got = pass.run(&[0.2], 1e-4, None).map_err(|m| m.error).unwrap();
        assert!(mean_abs_diff(&got.frames[0], &frames[2]) < 8.0);
        std::fs::remove_file(&path).unwrap();
    }

    #[test]
    fn missing_timestamps_are_errors() {
        let (path, _) = test_video("late");
        let err = decode_frames(&path, &[0.5, 2.5], 1e-4).unwrap_err();
        let msg = err.to_string();
        assert!(matches!(err, VideoError::TimestampNotFound { .. }), "{msg}");
        assert!(
            msg.contains(&path.display().to_string()) && msg.contains("2.5") && msg.contains("1.1"),
            "{msg}"
        );
        // Between two frames, beyond the tolerance.
        let err = decode_frames(&path, &[0.35], 1e-4).unwrap_err();
        assert!(matches!(err, VideoError::TimestampNotFound { .. }), "{err}");
        let err = decode_frames(&path, &[0.5, 0.4], 1e-4).unwrap_err();
        assert!(matches!(err, VideoError::InvalidInput { .. }), "{err}");
        std::fs::remove_file(&path).unwrap();
    }

    #[test]
    fn bad_files_are_errors() {
        let (path, _) = test_video("bad");
        let bytes = std::fs::read(&path).unwrap();
        let truncated = temp_path("truncated.mp4");
        std::fs::write(&truncated, &bytes[..bytes.len() / 2]).unwrap();
        let err = decode_frames(&truncated, &[0.3], 1e-4).unwrap_err();
        assert!(err.to_string().contains(&truncated.display().to_string()), "{err}");

        // Random bytes (xorshift), not a video.
        let mut s = 0x9e37_79b9_7f4a_7c15u64;
        let noise: Vec<u8> = (0..10_000)
            .map(|_| {
                s ^= s << 13;
                s ^= s >> 7;
                s ^= s << 17;
                s as u8
            })
            .collect();
        let random = temp_path("random.mp4");
        std::fs::write(&random, noise).unwrap();
        let err = decode_frames(&random, &[0.0], 1e-4).unwrap_err();
        assert!(err.to_string().contains(&random.display().to_string()), "{err}");

        let missing = temp_path("missing.mp4");
        let err = decode_frames(&missing, &[0.0], 1e-4).unwrap_err();
        assert!(matches!(err, VideoError::Missing { .. }), "{err}");
        for p in [path, truncated, random] {
            std::fs::remove_file(p).unwrap();
        }
    }

    #[test]
    fn encode_rejects_bad_input() {
        let path = temp_path("reject.mp4");
        let err = encode_video(&path, W, H, 10, &[vec![0; 5]], "mpeg4").unwrap_err();
        assert!(matches!(err, VideoError::InvalidInput { .. }), "{err}");
        let err = encode_video(&path, W, H, 10, &[moving_square(0)], "no-such-encoder").unwrap_err();
        assert!(matches!(err, VideoError::EncoderUnavailable { .. }), "{err}");
        assert!(!path.exists());
    }
}

//! Animated GIFs of Push-T episodes, shown at the control rate (10 Hz), the
//! last frame held for a second and a half, each frame a scene under two
//! lines of text.
//! - Evaluated episodes (`arpc eval --video`, `arpc demo`): a frame at the
//!   start and after every control step, the scene with the plan being
//!   executed drawn on it, under the seed, the step and the goal's coverage.
//! - A replay buffer's episodes (`arpc data --video`): a frame a recorded
//!   step, built by the caller.

use crate::canvas::Canvas;
use arpc_runtime::rollout::EpisodeResult;
use arpc_sim::render::Image;

/// Height of the text above each scene.
const HEADER: usize = 20;
/// A frame's time in hundredths of a second: one 10 Hz control step.
const STEP_CS: u16 = 10;
/// The last frame's.
const LAST_CS: u16 = 150;

/// One frame of a video: two lines of text over a scene.
pub struct VideoFrame<'a> {
    pub lines: [String; 2],
    pub scene: &'a Image,
}

/// The episode's video frames as GIF bytes.
pub fn episode_gif(r: &EpisodeResult) -> Result<Vec<u8>, String> {
    let frames: Vec<VideoFrame<'_>> = r
        .video
        .iter()
        .enumerate()
        .map(|(k, f)| {
            let last = k + 1 == r.video.len();
            let outcome = if last && r.success { " success" } else { "" };
            VideoFrame {
                lines: [
                    format!("seed {} step {}", r.seed, f.step),
                    format!("coverage {:.2}{outcome}", f.coverage),
                ],
                scene: &f.image,
            }
        })
        .collect();
    gif(&frames, &format!("episode {}", r.seed))
}

/// Frames of one size as GIF bytes; `what` names the video in errors.
pub fn gif(frames: &[VideoFrame<'_>], what: &str) -> Result<Vec<u8>, String> {
    let first = frames
        .first()
        .ok_or_else(|| format!("{what} has no video frames"))?;
    let (w, h) = (first.scene.width, first.scene.height + HEADER);
    let too_big = |_| format!("a {w} x {h} frame is too large for a GIF");
    let (gw, gh) = (
        u16::try_from(w).map_err(too_big)?,
        u16::try_from(h).map_err(too_big)?,
    );
    let mut out = Vec::new();
    {
        let fail = |e: gif::EncodingError| format!("cannot encode the video: {e}");
        let mut enc = gif::Encoder::new(&mut out, gw, gh, &[]).map_err(fail)?;
        enc.set_repeat(gif::Repeat::Infinite).map_err(fail)?;
        for (k, f) in frames.iter().enumerate() {
            if (f.scene.width, f.scene.height + HEADER) != (w, h) {
                return Err(format!(
                    "{what}: frame {k} is {} x {}, the first {w} x {}",
                    f.scene.width, f.scene.height, first.scene.height
                ));
            }
            let mut cv = Canvas::new(w, h);
            cv.text(2, 2, &f.lines[0]);
            cv.text(2, 11, &f.lines[1]);
            match cv.px.get_mut(w * HEADER * 3..) {
                Some(scene) if scene.len() == f.scene.data.len() => {
                    scene.copy_from_slice(&f.scene.data)
                }
                _ => return Err(format!("{what}: frame {k} is not RGB")),
            }
            // the quantiser's fastest setting: flat colours need no better
            let mut frame = gif::Frame::from_rgb_speed(gw, gh, &cv.px, 30);
            frame.delay = if k + 1 == frames.len() {
                LAST_CS
            } else {
                STEP_CS
            };
            enc.write_frame(&frame).map_err(fail)?;
        }
    }
    Ok(out)
}

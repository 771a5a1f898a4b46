//! Animated GIFs of evaluated episodes (`arpc eval --video`, `arpc demo`):
//! a frame at the start and after every control step, shown for one control
//! period (Push-T runs at 10 Hz), the last held for a second and a half; each
//! frame is the scene with the plan being executed drawn on it, under a line
//! with the seed, the step and the goal's coverage.

use crate::canvas::Canvas;
use arpc_runtime::rollout::EpisodeResult;

/// Height of the text above each scene.
const HEADER: usize = 20;
/// A frame's time in hundredths of a second: one 10 Hz control step.
const STEP_CS: u16 = 10;
/// The last frame's.
const LAST_CS: u16 = 150;

/// The episode's video frames as GIF bytes.
pub fn episode_gif(r: &EpisodeResult) -> Result<Vec<u8>, String> {
    let first = r
        .video
        .first()
        .ok_or_else(|| format!("episode {} has no video frames", r.seed))?;
    let (w, h) = (first.image.width, first.image.height + HEADER);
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
        for (k, f) in r.video.iter().enumerate() {
            if (f.image.width, f.image.height + HEADER) != (w, h) {
                return Err(format!(
                    "episode {}: frame {k} is {} x {}, the first {w} x {}",
                    r.seed, f.image.width, f.image.height, first.image.height
                ));
            }
            let mut cv = Canvas::new(w, h);
            cv.text(2, 2, &format!("seed {} step {}", r.seed, f.step));
            let last = k + 1 == r.video.len();
            let outcome = if last && r.success { " success" } else { "" };
            cv.text(2, 11, &format!("coverage {:.2}{outcome}", f.coverage));
            match cv.px.get_mut(w * HEADER * 3..) {
                Some(scene) if scene.len() == f.image.data.len() => {
                    scene.copy_from_slice(&f.image.data)
                }
                _ => return Err(format!("episode {}: frame {k} is not RGB", r.seed)),
            }
            // the quantiser's fastest setting: flat colours need no better
            let mut frame = gif::Frame::from_rgb_speed(gw, gh, &cv.px, 30);
            frame.delay = if last { LAST_CS } else { STEP_CS };
            enc.write_frame(&frame).map_err(fail)?;
        }
    }
    Ok(out)
}

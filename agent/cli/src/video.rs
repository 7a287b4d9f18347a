//! Episode videos: GIF written natively, MP4 through `ffmpeg` when it is on PATH.
use anyhow::{bail, Context, Result};
use std::io::Write;
use std::path::Path;
use std::process::{Command, Stdio};

/// RGB frames (H x W x 3, row-major) of one episode.
#[derive(Default)]
pub struct Video {
    pub side: usize,
    pub frames: Vec<Vec<u8>>,
}

impl Video {
    /// Adds the newest frame of a stacked observation [3*stack, H, W] (channels first).
    pub fn push_stacked(&mut self, pixels: &[u8], side: usize) {
        let plane = side * side;
        if side == 0 || pixels.len() < 3 * plane {
            return;
        }
        let newest = &pixels[pixels.len() - 3 * plane..];
        let mut rgb = vec![0u8; 3 * plane];
        for i in 0..plane {
            for c in 0..3 {
                rgb[3 * i + c] = newest[c * plane + i];
            }
        }
        self.side = side;
        self.frames.push(rgb);
    }

    /// Writes the video; the format follows the extension (.gif or .mp4).
    pub fn save(&self, path: &Path, fps: u32) -> Result<()> {
        if self.frames.is_empty() {
            bail!(
                "no frames to write to {} (the session has no pixels)",
                path.display()
            );
        }
        match path.extension().and_then(|e| e.to_str()) {
            Some("gif") => self.save_gif(path, fps),
            Some("mp4") => self.save_mp4(path, fps),
            _ => bail!("--video {}: use a .gif or .mp4 file name", path.display()),
        }
    }

    fn save_gif(&self, path: &Path, fps: u32) -> Result<()> {
        let side = u16::try_from(self.side).context("frame too large for GIF")?;
        let file =
            std::fs::File::create(path).with_context(|| format!("creating {}", path.display()))?;
        let mut enc = gif::Encoder::new(std::io::BufWriter::new(file), side, side, &[])?;
        enc.set_repeat(gif::Repeat::Infinite)?;
        for rgb in &self.frames {
            let mut frame = gif::Frame::from_rgb_speed(side, side, rgb, 10);
            frame.delay = (100 / fps.max(1)) as u16;
            enc.write_frame(&frame)?;
        }
        Ok(())
    }

    fn save_mp4(&self, path: &Path, fps: u32) -> Result<()> {
        let size = format!("{0}x{0}", self.side);
        let mut child = cp3er_agent::signals::unblocked_in_child(&mut Command::new("ffmpeg"))
            .args([
                "-y",
                "-loglevel",
                "error",
                "-f",
                "rawvideo",
                "-pix_fmt",
                "rgb24",
                "-s",
                &size,
            ])
            .args([
                "-r",
                &fps.to_string(),
                "-i",
                "-",
                "-pix_fmt",
                "yuv420p",
                "-vf",
                "pad=ceil(iw/2)*2:ceil(ih/2)*2",
            ])
            .arg(path)
            .stdin(Stdio::piped())
            .spawn()
            .context(
                "--video .mp4 needs ffmpeg on PATH (apt-get install ffmpeg), or use a .gif name",
            )?;
        if let Some(mut stdin) = child.stdin.take() {
            for f in &self.frames {
                stdin.write_all(f)?;
            }
        }
        let status = child.wait()?;
        if !status.success() {
            bail!("ffmpeg failed ({status}) writing {}", path.display());
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn newest_frame_is_taken_channels_last() {
        // 2 stacked frames of 2x2: the first all zeros, the second R=1.., G=10.., B=20..
        let mut px = vec![0u8; 12];
        px.extend([1, 2, 3, 4, 10, 11, 12, 13, 20, 21, 22, 23]);
        let mut v = Video::default();
        v.push_stacked(&px, 2);
        assert_eq!(
            v.frames[0],
            vec![1, 10, 20, 2, 11, 21, 3, 12, 22, 4, 13, 23]
        );
        let dir = std::env::temp_dir().join(format!("cp3er-video-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let gif = dir.join("v.gif");
        v.save(&gif, 10).unwrap();
        let bytes = std::fs::read(&gif).unwrap();
        assert_eq!(&bytes[..6], b"GIF89a");
        assert!(v.save(&dir.join("v.avi"), 10).is_err());
        std::fs::remove_dir_all(dir).unwrap();
    }
}

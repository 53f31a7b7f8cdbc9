//! Sample windows within episodes: for frame t, the T_o observation frames ending at t
//! (repeating the episode's first frame before its start) and the H actions t … t + H − 1
//! (repeating the last action past the episode's end, with `action_is_pad` set). Episode
//! boundaries are never crossed.

use crate::error::{DataError, Result};

/// One episode: frames `from .. to` of the dataset (global frame indices, `to` exclusive).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Episode {
    pub index: u64,
    pub from: usize,
    pub to: usize,
}

impl Episode {
    pub fn len(&self) -> usize {
        self.to - self.from
    }

    pub fn is_empty(&self) -> bool {
        self.to <= self.from
    }
}

/// Validated episodes covering frames `0 .. total` without gaps or overlaps.
#[derive(Debug, Clone)]
pub struct EpisodeIndex {
    episodes: Vec<Episode>,
    total: usize,
}

impl EpisodeIndex {
    /// Checks that episodes, in index order, tile `0 .. total_frames` exactly.
    pub fn new(mut episodes: Vec<Episode>, total_frames: usize) -> Result<Self> {
        episodes.sort_by_key(|e| e.from);
        let mut expected_from = 0;
        for e in &episodes {
            if e.is_empty() {
                return Err(DataError::Episodes(format!(
                    "episode {} is empty (frames {}..{})",
                    e.index, e.from, e.to
                )));
            }
            if e.from < expected_from {
                return Err(DataError::Episodes(format!(
                    "episode {} (frames {}..{}) overlaps the previous episode, which ends at {expected_from}",
                    e.index, e.from, e.to
                )));
            }
            if e.from > expected_from {
                return Err(DataError::Episodes(format!(
                    "frames {expected_from}..{} belong to no episode (gap before episode {})",
                    e.from, e.index
                )));
            }
            expected_from = e.to;
        }
        if expected_from != total_frames {
            return Err(DataError::Episodes(format!(
                "episodes cover frames 0..{expected_from} but the dataset has {total_frames} frames"
            )));
        }
        Ok(Self { episodes, total: total_frames })
    }

    pub fn episodes(&self) -> &[Episode] {
        &self.episodes
    }

    pub fn total_frames(&self) -> usize {
        self.total
    }

    /// The episode holding global frame `frame`.
    pub fn episode_of(&self, frame: usize) -> Option<&Episode> {
        let i = self.episodes.partition_point(|e| e.to <= frame);
        self.episodes.get(i).filter(|e| e.from <= frame)
    }
}

/// The window shape of one training sample.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ChunkPlan {
    /// T_o: observation frames per sample.
    pub t_obs: usize,
    /// H: actions per chunk.
    pub horizon: usize,
}

/// The frames of one sample and its pad mask.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Window {
    /// T_o global frame indices, oldest first, ending at t.
    pub observation_frames: Vec<usize>,
    /// H global frame indices of the actions (the last real one repeated past the end).
    pub action_frames: Vec<usize>,
    /// H flags: true where the action is padding (LeRobot's `action_is_pad`).
    pub action_is_pad: Vec<bool>,
}

impl ChunkPlan {
    /// The window of global frame `t` within `episode`.
    pub fn window(&self, episode: &Episode, t: usize) -> Window {
        assert!(episode.from <= t && t < episode.to, "frame {t} is outside episode {}", episode.index);
        let observation_frames =
            (0..self.t_obs).map(|k| (t + k + 1).saturating_sub(self.t_obs).max(episode.from)).collect();
        let last = episode.to - 1;
        let action_frames = (0..self.horizon).map(|k| (t + k).min(last)).collect();
        let action_is_pad = (0..self.horizon).map(|k| t + k > last).collect();
        Window { observation_frames, action_frames, action_is_pad }
    }

    /// The action chunk (H × d) and its mask (H; 1 real, 0 pad) of frame `t`, gathered from
    /// the dataset's actions (frames × d, row-major).
    pub fn action_chunk(
        &self,
        actions: &[f32],
        dim: usize,
        episode: &Episode,
        t: usize,
    ) -> (Vec<f32>, Vec<f32>) {
        let w = self.window(episode, t);
        let chunk =
            w.action_frames.iter().flat_map(|&f| actions[f * dim..(f + 1) * dim].iter().copied()).collect();
        let mask = w.action_is_pad.iter().map(|&p| if p { 0.0 } else { 1.0 }).collect();
        (chunk, mask)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn eps() -> Vec<Episode> {
        vec![Episode { index: 0, from: 0, to: 5 }, Episode { index: 1, from: 5, to: 8 }]
    }

    #[test]
    fn windows_never_cross_episode_boundaries() {
        let plan = ChunkPlan { t_obs: 2, horizon: 4 };
        let index = EpisodeIndex::new(eps(), 8).unwrap();
        let second = index.episode_of(5).unwrap();
        assert_eq!(second.index, 1);
        let w = plan.window(second, 5);
        assert_eq!(w.observation_frames, vec![5, 5]); // repeats the first frame, not frame 4
        assert_eq!(w.action_frames, vec![5, 6, 7, 7]);
        assert_eq!(w.action_is_pad, vec![false, false, false, true]);
        let first = index.episode_of(3).unwrap();
        let w = plan.window(first, 3);
        assert_eq!(w.observation_frames, vec![2, 3]);
        assert_eq!(w.action_frames, vec![3, 4, 4, 4]);
        assert_eq!(w.action_is_pad, vec![false, false, true, true]);
        assert!(index.episode_of(8).is_none());
    }

    #[test]
    fn action_chunks_pad_with_the_last_action() {
        let plan = ChunkPlan { t_obs: 1, horizon: 3 };
        let actions: Vec<f32> = (0..8).flat_map(|f| [f as f32, -(f as f32)]).collect();
        let ep = Episode { index: 1, from: 5, to: 8 };
        let (chunk, mask) = plan.action_chunk(&actions, 2, &ep, 7);
        assert_eq!(chunk, vec![7.0, -7.0, 7.0, -7.0, 7.0, -7.0]);
        assert_eq!(mask, vec![1.0, 0.0, 0.0]);
    }

    #[test]
    fn bad_episode_ranges_are_named() {
        let overlap = vec![Episode { index: 0, from: 0, to: 5 }, Episode { index: 1, from: 4, to: 8 }];
        let e = EpisodeIndex::new(overlap, 8).unwrap_err().to_string();
        assert!(e.contains("episode 1 (frames 4..8) overlaps"), "{e}");
        let gap = vec![Episode { index: 0, from: 0, to: 5 }, Episode { index: 1, from: 6, to: 8 }];
        let e = EpisodeIndex::new(gap, 8).unwrap_err().to_string();
        assert!(e.contains("frames 5..6 belong to no episode (gap before episode 1)"), "{e}");
        let empty = vec![Episode { index: 3, from: 0, to: 0 }];
        assert!(EpisodeIndex::new(empty, 0).unwrap_err().to_string().contains("episode 3 is empty"));
        let short = EpisodeIndex::new(eps(), 9).unwrap_err().to_string();
        assert!(short.contains("cover frames 0..8 but the dataset has 9 frames"), "{short}");
    }
}

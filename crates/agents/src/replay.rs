//! The replay buffer: every step stored once, windows assembled when sampling.
//!
//! The thesis stored a whole window per transition, L times the memory; here each frame is kept
//! once with the index of its episode's first frame, and a sampled transition's window is
//! gathered from the frames before it, zero-padded before the episode's start, exactly as
//! [`polab_envs::Window`] builds it while acting.

use std::collections::VecDeque;

use rand::Rng;
use serde::{Deserialize, Serialize};

/// One stored transition; its state is the window ending at frame `frame`, its next state the
/// window ending at `frame + 1`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
struct Transition {
    frame: u64,
    episode_start: u64,
    reward: f32,
    cost: f32,
    terminated: bool,
}

/// A sampled batch, row-major, ready to become tensors.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Batch {
    /// Rows in the batch.
    pub size: usize,
    /// States, `[size, L, H]`.
    pub windows: Vec<f32>,
    /// Actions, `[size, A]`.
    pub actions: Vec<f32>,
    /// Rewards, `[size]`.
    pub rewards: Vec<f32>,
    /// Costs, `[size]`.
    pub costs: Vec<f32>,
    /// Next states, `[size, L, H]`.
    pub next_windows: Vec<f32>,
    /// `1 - terminated`, `[size]`: 0 stops the bootstrap. Truncated steps keep 1.
    pub not_done: Vec<f32>,
}

/// Frames and transitions, optionally bounded to the newest `capacity` transitions.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ReplayBuffer {
    len: usize,
    dim: usize,
    action_dim: usize,
    capacity: Option<usize>,
    /// Frames from global index `first_frame` on, `dim` values each.
    frames: VecDeque<f32>,
    first_frame: u64,
    /// The current episode's first frame, or `None` before the first episode starts.
    episode_start: Option<u64>,
    transitions: VecDeque<Transition>,
    actions: VecDeque<f32>,
}

impl ReplayBuffer {
    /// A buffer for windows of `len` frames of `dim` features and `action_dim` actions; `None`
    /// keeps every transition (thesis table A.1).
    pub fn new(len: usize, dim: usize, action_dim: usize, capacity: Option<usize>) -> Self {
        Self {
            len,
            dim,
            action_dim,
            capacity,
            frames: VecDeque::new(),
            first_frame: 0,
            episode_start: None,
            transitions: VecDeque::new(),
            actions: VecDeque::new(),
        }
    }

    /// Number of stored transitions.
    pub fn len(&self) -> usize {
        self.transitions.len()
    }

    /// True if and only if no transition is stored.
    pub fn is_empty(&self) -> bool {
        self.transitions.is_empty()
    }

    /// Number of stored frames (about one per transition, plus one per episode).
    pub fn frames(&self) -> usize {
        self.frames.len() / self.dim
    }

    fn next_frame(&self) -> u64 {
        self.first_frame + self.frames() as u64
    }

    /// Starts an episode with its first observation.
    pub fn start_episode(&mut self, obs: &[f32]) {
        assert_eq!(
            obs.len(),
            self.dim,
            "observation size differs from the buffer's"
        );
        self.episode_start = Some(self.next_frame());
        self.frames.extend(obs);
    }

    /// Stores one step: the action taken in the newest frame, and what followed.
    ///
    /// # Panics
    /// If no episode was started, or a size differs from the buffer's.
    pub fn push(
        &mut self,
        action: &[f32],
        reward: f64,
        cost: f64,
        next_obs: &[f32],
        terminated: bool,
    ) {
        let episode_start = self.episode_start.expect("start_episode before push");
        assert_eq!(
            action.len(),
            self.action_dim,
            "action size differs from the buffer's"
        );
        assert_eq!(
            next_obs.len(),
            self.dim,
            "observation size differs from the buffer's"
        );
        let frame = self.next_frame() - 1;
        self.transitions.push_back(Transition {
            frame,
            episode_start,
            reward: reward as f32,
            cost: cost as f32,
            terminated,
        });
        self.actions.extend(action);
        self.frames.extend(next_obs);
        if let Some(capacity) = self.capacity {
            while self.transitions.len() > capacity {
                self.transitions.pop_front();
                self.actions.drain(..self.action_dim);
            }
            self.drop_unreferenced_frames();
        }
    }

    /// Frees frames no remaining window can reach.
    fn drop_unreferenced_frames(&mut self) {
        let Some(oldest) = self.transitions.front() else {
            return;
        };
        let needed = oldest
            .frame
            .saturating_sub(self.len as u64 - 1)
            .max(oldest.episode_start);
        if needed > self.first_frame {
            let drop = (needed - self.first_frame) as usize;
            self.frames.drain(..drop * self.dim);
            self.first_frame = needed;
        }
    }

    /// Writes the window ending at `frame` into `out` (`len * dim` values).
    fn write_window(&self, frame: u64, episode_start: u64, out: &mut Vec<f32>) {
        let (a, b) = self.frames.as_slices();
        for age in (0..self.len as u64).rev() {
            match frame.checked_sub(age).filter(|f| *f >= episode_start) {
                Some(f) => {
                    let start = (f - self.first_frame) as usize * self.dim;
                    for i in start..start + self.dim {
                        out.push(if i < a.len() { a[i] } else { b[i - a.len()] });
                    }
                }
                None => out.extend(std::iter::repeat_n(0.0, self.dim)),
            }
        }
    }

    /// `size` transitions drawn uniformly with replacement.
    ///
    /// # Panics
    /// If the buffer is empty.
    pub fn sample(&self, size: usize, rng: &mut impl Rng) -> Batch {
        let window = size * self.len * self.dim;
        let mut batch = Batch {
            size: 0,
            windows: Vec::with_capacity(window),
            actions: Vec::with_capacity(size * self.action_dim),
            rewards: Vec::with_capacity(size),
            costs: Vec::with_capacity(size),
            next_windows: Vec::with_capacity(window),
            not_done: Vec::with_capacity(size),
        };
        self.sample_into(size, rng, &mut batch);
        batch
    }

    /// Appends `count` transitions drawn uniformly with replacement to `batch`.
    ///
    /// # Panics
    /// If `count` is not 0 and the buffer is empty.
    pub fn sample_into(&self, count: usize, rng: &mut impl Rng, batch: &mut Batch) {
        assert!(
            count == 0 || !self.is_empty(),
            "sampling from an empty replay buffer"
        );
        batch.size += count;
        for _ in 0..count {
            let i = rng.random_range(0..self.transitions.len());
            let t = self.transitions[i];
            self.write_window(t.frame, t.episode_start, &mut batch.windows);
            self.write_window(t.frame + 1, t.episode_start, &mut batch.next_windows);
            let a = i * self.action_dim;
            batch
                .actions
                .extend(self.actions.range(a..a + self.action_dim));
            batch.rewards.push(t.reward);
            batch.costs.push(t.cost);
            batch.not_done.push(if t.terminated { 0.0 } else { 1.0 });
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use polab_envs::Window;
    use rand::SeedableRng;

    /// Two episodes of 1-feature frames 1, 2, 3 (then terminated) and 10, 20.
    fn two_episodes(capacity: Option<usize>) -> ReplayBuffer {
        let mut buffer = ReplayBuffer::new(3, 1, 1, capacity);
        buffer.start_episode(&[1.0]);
        buffer.push(&[0.1], 1.0, 0.0, &[2.0], false);
        buffer.push(&[0.2], 2.0, 0.5, &[3.0], true);
        buffer.start_episode(&[10.0]);
        buffer.push(&[0.3], 3.0, 0.0, &[20.0], false);
        buffer
    }

    /// A sampled row: window, next window, action, reward, not-done.
    type Row = (Vec<f32>, Vec<f32>, f32, f32, f32);

    fn sample_all(buffer: &ReplayBuffer) -> Vec<Row> {
        let mut rng = rand_pcg::Pcg64Mcg::seed_from_u64(0);
        let batch = buffer.sample(200, &mut rng);
        let w = 3;
        let mut rows: Vec<_> = (0..batch.size)
            .map(|i| {
                (
                    batch.windows[i * w..(i + 1) * w].to_vec(),
                    batch.next_windows[i * w..(i + 1) * w].to_vec(),
                    batch.actions[i],
                    batch.rewards[i],
                    batch.not_done[i],
                )
            })
            .collect();
        rows.sort_by(|a, b| a.2.total_cmp(&b.2));
        rows.dedup();
        rows
    }

    #[test]
    fn windows_are_zero_padded_at_episode_starts_and_never_cross_episodes() {
        let rows = sample_all(&two_episodes(None));
        assert_eq!(
            rows,
            vec![
                (vec![0.0, 0.0, 1.0], vec![0.0, 1.0, 2.0], 0.1, 1.0, 1.0),
                (vec![0.0, 1.0, 2.0], vec![1.0, 2.0, 3.0], 0.2, 2.0, 0.0),
                (vec![0.0, 0.0, 10.0], vec![0.0, 10.0, 20.0], 0.3, 3.0, 1.0),
            ]
        );
    }

    #[test]
    fn sampled_windows_equal_the_windows_seen_while_acting() {
        let mut buffer = ReplayBuffer::new(4, 2, 1, None);
        let mut window = Window::new(4, 2);
        let mut seen = Vec::new();
        let frame = |t: usize| [t as f32, -(t as f32)];
        window.reset(&frame(0));
        buffer.start_episode(&frame(0));
        for t in 1..7 {
            seen.push(window.as_slice().to_vec());
            buffer.push(&[t as f32], 0.0, 0.0, &frame(t), false);
            window.push(&frame(t));
        }
        let mut rng = rand_pcg::Pcg64Mcg::seed_from_u64(1);
        let batch = buffer.sample(100, &mut rng);
        for i in 0..batch.size {
            let t = batch.actions[i] as usize;
            assert_eq!(&batch.windows[i * 8..(i + 1) * 8], seen[t - 1].as_slice());
        }
    }

    #[test]
    fn a_bounded_buffer_keeps_the_newest_transitions_and_their_windows() {
        let buffer = two_episodes(Some(2));
        assert_eq!(buffer.len(), 2);
        let rows = sample_all(&buffer);
        assert_eq!(rows.len(), 2);
        assert_eq!(
            rows[0].0,
            vec![0.0, 1.0, 2.0],
            "frames the window needs survive eviction"
        );
        assert_eq!(rows[1].2, 0.3);
    }

    #[test]
    fn a_bounded_buffer_frees_frames_no_window_needs() {
        let mut buffer = ReplayBuffer::new(2, 1, 1, Some(10));
        buffer.start_episode(&[0.0]);
        for t in 1..1000 {
            buffer.push(&[0.0], 0.0, 0.0, &[t as f32], false);
        }
        assert_eq!(buffer.len(), 10);
        assert!(buffer.frames() <= 12, "{} frames kept", buffer.frames());
    }

    #[test]
    fn memory_grows_with_steps_not_with_the_window() {
        let mut buffer = ReplayBuffer::new(320, 6, 3, None);
        buffer.start_episode(&[0.0; 6]);
        for _ in 0..1000 {
            buffer.push(&[0.0; 3], 0.0, 0.0, &[0.0; 6], false);
        }
        assert_eq!(buffer.frames(), 1001);
    }
}

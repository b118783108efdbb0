//! The agent's view: the last L observation frames, zero-padded at the start of an episode.

/// The last `len` frames of `dim` features each, oldest first, as one `len x dim` row-major
/// block. Frames before the episode's first are zeros, so a window is always full size.
///
/// Agents, heuristic controllers and the replay buffer all see observations through this one
/// layout, so what a policy was trained on is exactly what it acts on.
#[derive(Debug, Clone, PartialEq)]
pub struct Window {
    len: usize,
    dim: usize,
    data: Vec<f32>,
    filled: usize,
}

impl Window {
    /// An empty window of `len` frames of `dim` features.
    ///
    /// # Panics
    /// If `len` is zero: a window must hold at least the current frame.
    pub fn new(len: usize, dim: usize) -> Self {
        assert!(len > 0, "a window holds at least one frame");
        Self {
            len,
            dim,
            data: vec![0.0; len * dim],
            filled: 0,
        }
    }

    /// Starts a new episode: every frame becomes padding, then `first` is pushed.
    pub fn reset(&mut self, first: &[f32]) {
        self.data.fill(0.0);
        self.filled = 0;
        self.push(first);
    }

    /// Appends the newest frame, dropping the oldest.
    ///
    /// # Panics
    /// If `frame` does not have `dim` features.
    pub fn push(&mut self, frame: &[f32]) {
        assert_eq!(
            frame.len(),
            self.dim,
            "frame size differs from the window's"
        );
        self.data.copy_within(self.dim.., 0);
        let start = self.data.len() - self.dim;
        self.data[start..].copy_from_slice(frame);
        self.filled = (self.filled + 1).min(self.len);
    }

    /// The whole window, `len x dim`, oldest frame first.
    pub fn as_slice(&self) -> &[f32] {
        &self.data
    }

    /// The newest frame.
    pub fn latest(&self) -> &[f32] {
        &self.data[self.data.len() - self.dim..]
    }

    /// The frame `age` steps before the newest (`age = 0` is the newest), or `None` if the
    /// episode is not that old yet.
    pub fn frame(&self, age: usize) -> Option<&[f32]> {
        (age < self.filled).then(|| {
            let start = (self.len - 1 - age) * self.dim;
            &self.data[start..start + self.dim]
        })
    }

    /// How many frames are real observations of this episode (at most `len`).
    pub fn filled(&self) -> usize {
        self.filled
    }

    /// Number of frames, L.
    pub fn len(&self) -> usize {
        self.len
    }

    /// Always false: a window holds at least one frame. Here for clippy's `len_without_is_empty`.
    pub fn is_empty(&self) -> bool {
        false
    }

    /// Features per frame.
    pub fn dim(&self) -> usize {
        self.dim
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_new_episode_is_zero_padded_before_its_first_frame() {
        let mut window = Window::new(3, 2);
        window.push(&[9.0, 9.0]);
        window.reset(&[1.0, 2.0]);
        assert_eq!(window.as_slice(), &[0.0, 0.0, 0.0, 0.0, 1.0, 2.0]);
        assert_eq!(window.filled(), 1);
        assert_eq!(window.frame(0), Some(&[1.0, 2.0][..]));
        assert_eq!(window.frame(1), None);
    }

    #[test]
    fn pushing_past_the_length_drops_the_oldest_frame() {
        let mut window = Window::new(2, 1);
        window.reset(&[1.0]);
        window.push(&[2.0]);
        window.push(&[3.0]);
        assert_eq!(window.as_slice(), &[2.0, 3.0]);
        assert_eq!(window.latest(), &[3.0]);
        assert_eq!(window.frame(1), Some(&[2.0][..]));
        assert_eq!(window.filled(), 2);
    }

    proptest::proptest! {
        #[test]
        fn a_window_is_the_last_len_frames_with_zeros_before_the_first(
            len in 1usize..8,
            frames in proptest::collection::vec(proptest::collection::vec(-5.0f32..5.0, 2), 1..20),
        ) {
            let mut window = Window::new(len, 2);
            window.reset(&frames[0]);
            for frame in &frames[1..] {
                window.push(frame);
            }
            let kept = frames.len().min(len);
            let mut expected = vec![0.0; (len - kept) * 2];
            expected.extend(frames[frames.len() - kept..].iter().flatten());
            proptest::prop_assert_eq!(window.as_slice(), expected.as_slice());
            proptest::prop_assert_eq!(window.filled(), kept);
        }
    }
}

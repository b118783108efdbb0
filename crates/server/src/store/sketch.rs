//! Long series kept small for charts: a series' points summarised in at most [`CELLS`] cells
//! of equal width in environment steps, a power of two that doubles (merging neighbouring
//! cells) as the series grows. A chart over a thousand long series then reads a thousand rows,
//! one packed sketch each, however long the series, and buckets their cells itself.
//!
//! A cell keeps the count, sum and extremes of its points and the first and last step among
//! them. In a chart's bucket it counts whole when its points lie in that bucket; a cell whose
//! points straddle buckets is shared between them in proportion to how much of its span of
//! steps falls in each, its extremes counted in each. Means are then exact where points spread
//! evenly over each straddling cell's steps, and a point is never more than one cell, under
//! half a bucket of a 500-bucket chart, from its own bucket.

use super::{Result, StoreError};

/// The most cells a sketch holds.
pub(super) const CELLS: usize = 1024;
/// A series gets a sketch once it holds this many points: shorter ones are charted from their
/// points.
pub(super) const SKETCH_FROM: i64 = 256;

/// The points of one span of steps.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(super) struct Cell {
    pub n: f64,
    pub total: f64,
    pub lo: f64,
    pub hi: f64,
    /// The smallest and largest step of its points.
    pub first: i64,
    pub last: i64,
}

impl Cell {
    /// One point, as a cell of its own.
    pub fn of(step: i64, value: f64) -> Self {
        Self {
            n: 1.0,
            total: value,
            lo: value,
            hi: value,
            first: step,
            last: step,
        }
    }

    fn merge(&mut self, other: &Cell) {
        self.n += other.n;
        self.total += other.total;
        self.lo = self.lo.min(other.lo);
        self.hi = self.hi.max(other.hi);
        self.first = self.first.min(other.first);
        self.last = self.last.max(other.last);
    }
}

/// A series' sketch: cell `k` holds its points of steps in `[k width, (k + 1) width)`.
#[derive(Debug, Clone, PartialEq)]
pub(super) struct Sketch {
    pub width: i64,
    pub cells: Vec<Option<Cell>>,
}

/// The bytes of a cell: six 8-byte little-endian numbers.
const CELL_BYTES: usize = 48;

impl Default for Sketch {
    fn default() -> Self {
        Self {
            width: 1,
            cells: Vec::new(),
        }
    }
}

impl Sketch {
    /// Adds a point; steps below 0 count as 0, as charts' buckets start there.
    pub fn add(&mut self, step: i64, value: f64) {
        let step = step.max(0);
        while step / self.width >= CELLS as i64 {
            self.coarsen();
        }
        let k = (step / self.width) as usize;
        if self.cells.len() <= k {
            self.cells.resize(k + 1, None);
        }
        match &mut self.cells[k] {
            Some(cell) => cell.merge(&Cell::of(step, value)),
            empty => *empty = Some(Cell::of(step, value)),
        }
    }

    /// Doubles the width: each pair of neighbouring cells becomes one.
    fn coarsen(&mut self) {
        self.width *= 2;
        self.cells = self
            .cells
            .chunks(2)
            .map(|pair| {
                pair.iter().flatten().fold(None, |merged: Option<Cell>, c| {
                    Some(merged.map_or(*c, |mut m| {
                        m.merge(c);
                        m
                    }))
                })
            })
            .collect();
    }

    /// The cells as stored: an empty cell is a count of 0.
    pub fn encode(&self) -> Vec<u8> {
        let mut bytes = Vec::with_capacity(self.cells.len() * CELL_BYTES);
        for cell in &self.cells {
            let c = cell.unwrap_or(Cell {
                n: 0.0,
                total: 0.0,
                lo: 0.0,
                hi: 0.0,
                first: 0,
                last: 0,
            });
            for v in [c.n, c.total, c.lo, c.hi] {
                bytes.extend_from_slice(&v.to_le_bytes());
            }
            bytes.extend_from_slice(&c.first.to_le_bytes());
            bytes.extend_from_slice(&c.last.to_le_bytes());
        }
        bytes
    }

    pub fn decode(width: i64, bytes: &[u8]) -> Result<Self> {
        if width < 1 || !bytes.len().is_multiple_of(CELL_BYTES) || bytes.len() / CELL_BYTES > CELLS
        {
            return Err(StoreError::Corrupt(format!(
                "a sketch of width {width} in {} bytes",
                bytes.len()
            )));
        }
        let word = |chunk: &[u8], k: usize| {
            let mut b = [0; 8];
            b.copy_from_slice(&chunk[8 * k..8 * k + 8]);
            b
        };
        let cells = bytes
            .chunks(CELL_BYTES)
            .map(|chunk| {
                let n = f64::from_le_bytes(word(chunk, 0));
                (n > 0.0).then(|| Cell {
                    n,
                    total: f64::from_le_bytes(word(chunk, 1)),
                    lo: f64::from_le_bytes(word(chunk, 2)),
                    hi: f64::from_le_bytes(word(chunk, 3)),
                    first: i64::from_le_bytes(word(chunk, 4)),
                    last: i64::from_le_bytes(word(chunk, 5)),
                })
            })
            .collect();
        Ok(Self { width, cells })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_growing_series_keeps_every_point_in_at_most_the_cells_it_may() {
        let mut sketch = Sketch::default();
        let steps: Vec<i64> = (0..100_000).map(|i| 3 * i + 7).collect();
        for &s in &steps {
            sketch.add(s, (s % 17) as f64);
        }
        assert!(sketch.cells.len() <= CELLS);
        assert_eq!(
            sketch.width, 512,
            "the least power of two that fits 300 000 steps"
        );
        let cells: Vec<Cell> = sketch.cells.iter().flatten().copied().collect();
        let n: f64 = cells.iter().map(|c| c.n).sum();
        let total: f64 = cells.iter().map(|c| c.total).sum();
        assert_eq!(n, 100_000.0);
        assert_eq!(total, steps.iter().map(|s| (s % 17) as f64).sum::<f64>());
        for (k, cell) in sketch.cells.iter().enumerate() {
            let Some(c) = cell else { continue };
            let span = k as i64 * sketch.width..(k as i64 + 1) * sketch.width;
            assert!(
                span.contains(&c.first) && span.contains(&c.last),
                "cell {k}: {c:?}"
            );
            assert_eq!((c.lo, c.hi), (0.0, 16.0));
        }
    }

    #[test]
    fn sketches_read_back_as_stored_and_refuse_bad_bytes() {
        let mut sketch = Sketch::default();
        for s in [0, 5, 5, 2000, 40_000] {
            sketch.add(s, s as f64 - 1.5);
        }
        assert!(sketch.cells.iter().any(Option::is_none), "gaps are kept");
        let back = Sketch::decode(sketch.width, &sketch.encode()).expect("decodes");
        assert_eq!(back, sketch);
        assert!(Sketch::decode(0, &[]).is_err());
        assert!(Sketch::decode(1, &[0; 47]).is_err());
    }
}

//! Fixed-capacity ring of transition rows stored in one flat `f32` vector.

#[derive(Debug)]
pub struct RingBuffer {
    row_len: usize,
    capacity: usize,
    data: Vec<f32>,
    len: usize,
    next: usize,
    total_inserted: u64,
}

impl RingBuffer {
    pub fn new(capacity: usize, row_len: usize) -> RingBuffer {
        RingBuffer {
            row_len,
            capacity,
            data: vec![0.0; capacity * row_len],
            len: 0,
            next: 0,
            total_inserted: 0,
        }
    }

    pub fn len(&self) -> usize {
        self.len
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    pub fn capacity(&self) -> usize {
        self.capacity
    }

    pub fn row_len(&self) -> usize {
        self.row_len
    }

    pub fn total_inserted(&self) -> u64 {
        self.total_inserted
    }

    /// Appends whole rows, overwriting the oldest once full. Returns the slot of each row in
    /// order through `on_slot` (samplers track per-slot state such as priorities).
    pub fn insert_rows(&mut self, rows: &[f32], mut on_slot: impl FnMut(usize)) {
        debug_assert_eq!(rows.len() % self.row_len, 0);
        for row in rows.chunks_exact(self.row_len) {
            let start = self.next * self.row_len;
            self.data[start..start + self.row_len].copy_from_slice(row);
            on_slot(self.next);
            self.next = (self.next + 1) % self.capacity;
            self.len = (self.len + 1).min(self.capacity);
            self.total_inserted += 1;
        }
    }

    pub fn row(&self, slot: usize) -> &[f32] {
        &self.data[slot * self.row_len..(slot + 1) * self.row_len]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn wraps_and_keeps_newest() {
        let mut b = RingBuffer::new(3, 2);
        let mut slots = Vec::new();
        b.insert_rows(&[1., 1., 2., 2., 3., 3., 4., 4.], |s| slots.push(s));
        assert_eq!(slots, vec![0, 1, 2, 0]);
        assert_eq!(b.len(), 3);
        assert_eq!(b.total_inserted(), 4);
        assert_eq!(b.row(0), &[4., 4.]);
        assert_eq!(b.row(1), &[2., 2.]);
    }
}

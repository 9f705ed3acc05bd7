//! Fixed-capacity ring of transition rows stored in one flat `f32` vector.

use shmrl_proto::wire::{write_sampled_slots, SampledSlot};
use std::mem::MaybeUninit;

/// How far a restored buffer's generations move on (see [`RingBuffer::move_generations_on`]).
pub const RESTORED_GENERATION_STEP: u32 = 1 << 24;

#[derive(Debug)]
pub struct RingBuffer {
    row_len: usize,
    capacity: usize,
    data: Vec<f32>,
    /// Writes into each slot so far: a batch row names its slot and generation, so a priority
    /// update for a slot overwritten since then can be told apart and ignored.
    generations: Vec<u32>,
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
            generations: vec![0; capacity],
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
    ///
    /// The rows go in with one copy per contiguous run of slots (two when the chunk wraps), not
    /// one per row.
    pub fn insert_rows(&mut self, rows: &[f32], mut on_slot: impl FnMut(usize)) {
        debug_assert_eq!(rows.len() % self.row_len, 0);
        let mut rest = rows;
        while !rest.is_empty() {
            let count = (rest.len() / self.row_len).min(self.capacity - self.next);
            let (run, after) = rest.split_at(count * self.row_len);
            let start = self.next * self.row_len;
            self.data[start..start + run.len()].copy_from_slice(run);
            for slot in self.next..self.next + count {
                // Only grows (a restore moves it further on): a priority drawn for an older
                // generation is stale. 2^32 writes into one slot are far beyond any run.
                self.generations[slot] = self.generations[slot].wrapping_add(1);
                on_slot(slot);
            }
            self.next = (self.next + count) % self.capacity;
            self.len = (self.len + count).min(self.capacity);
            self.total_inserted += count as u64;
            rest = after;
        }
    }

    /// Copies the held rows and their generations (slots `0..len`, in slot order) into `rows`
    /// and `generations`, reusing their memory; returns the slots held and the next slot
    /// written.
    pub fn copy_held_into(
        &self,
        rows: &mut Vec<f32>,
        generations: &mut Vec<u32>,
    ) -> (usize, usize) {
        rows.clear();
        rows.extend_from_slice(&self.data[..self.len * self.row_len]);
        generations.clear();
        generations.extend_from_slice(&self.generations[..self.len]);
        (self.len, self.next)
    }

    /// Puts back what [`Self::copy_held_into`] took (and the insert count); the caller checked the
    /// lengths against this buffer's capacity and row length.
    pub fn restore(
        &mut self,
        len: usize,
        next: usize,
        total_inserted: u64,
        rows: &[f32],
        generations: &[u32],
    ) {
        assert!(len <= self.capacity && next < self.capacity.max(1));
        assert_eq!(rows.len(), len * self.row_len);
        assert_eq!(generations.len(), len);
        self.data[..rows.len()].copy_from_slice(rows);
        self.data[rows.len()..].fill(0.0);
        self.generations[..len].copy_from_slice(generations);
        self.generations[len..].fill(0);
        self.len = len;
        self.next = next;
        self.total_inserted = total_inserted;
    }

    /// Moves every slot's generation [`RESTORED_GENERATION_STEP`] on, after a restore.
    ///
    /// Batches the server drew after its snapshot and before it died named slots with
    /// generations that the restored slots reach again as they are rewritten: a priority for
    /// such a batch, still in flight when the new life starts, would land on another row.
    /// Moved this far, those generations match nothing until a slot is rewritten 2^24 times.
    pub fn move_generations_on(&mut self) {
        for g in &mut self.generations {
            *g = g.wrapping_add(RESTORED_GENERATION_STEP);
        }
    }

    pub fn row(&self, slot: usize) -> &[f32] {
        &self.data[slot * self.row_len..(slot + 1) * self.row_len]
    }

    /// Writes into `slot` so far (0 for a slot never written).
    pub fn generation(&self, slot: usize) -> u32 {
        self.generations[slot]
    }

    /// Fills a batch payload (`wire::batch_payload_len(slots.len(), row_len)` floats, e.g. a
    /// loaned shared-memory slice): the rows of `slots`, their IS `weights`, and each row's
    /// slot and generation.
    pub fn write_batch(&self, slots: &[usize], weights: &[f32], out: &mut [MaybeUninit<f32>]) {
        let (count, row_len) = (slots.len(), self.row_len);
        assert_eq!(weights.len(), count);
        assert_eq!(
            out.len(),
            shmrl_proto::wire::batch_payload_len(count, row_len)
        );
        let (rows, rest) = out.split_at_mut(count * row_len);
        let (weights_out, ids_out) = rest.split_at_mut(count);
        for (dst, &slot) in rows.chunks_exact_mut(row_len).zip(slots) {
            dst.write_copy_of_slice(self.row(slot));
        }
        weights_out.write_copy_of_slice(weights);
        write_sampled_slots(
            slots.iter().map(|&slot| SampledSlot {
                slot: slot as u32,
                generation: self.generations[slot],
            }),
            ids_out,
        );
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
        assert_eq!(
            (b.generation(0), b.generation(1), b.generation(2)),
            (2, 1, 1)
        );
    }

    #[test]
    fn whole_chunk_copies_equal_row_by_row_inserts_for_every_chunk_size_and_wrap() {
        let (capacity, row_len) = (7, 3);
        let mut whole = RingBuffer::new(capacity, row_len);
        let mut by_row = RingBuffer::new(capacity, row_len);
        let (mut slots_whole, mut slots_by_row) = (Vec::new(), Vec::new());
        let mut value = 0.0f32;
        // Chunks shorter than, equal to and longer than the ring (17 rows wrap it twice).
        for rows in [1, 3, 5, 7, 2, 17, 4, 6] {
            let chunk: Vec<f32> = (0..rows * row_len)
                .map(|_| {
                    value += 1.0;
                    value
                })
                .collect();
            whole.insert_rows(&chunk, |s| slots_whole.push(s));
            for row in chunk.chunks_exact(row_len) {
                by_row.insert_rows(row, |s| slots_by_row.push(s));
            }
            assert_eq!(slots_whole, slots_by_row, "after a chunk of {rows}");
            assert_eq!(whole.data, by_row.data);
            assert_eq!(whole.generations, by_row.generations);
            assert_eq!(
                (whole.len(), whole.next, whole.total_inserted()),
                (by_row.len(), by_row.next, by_row.total_inserted())
            );
        }
        assert_eq!(whole.total_inserted(), 45);
    }

    #[test]
    fn batch_payload_holds_rows_weights_and_generations() {
        let mut b = RingBuffer::new(3, 2);
        b.insert_rows(&[1., 1., 2., 2., 3., 3., 4., 4.], |_| {});
        let slots = [0, 2, 0];
        let mut out = vec![MaybeUninit::uninit(); shmrl_proto::wire::batch_payload_len(3, 2)];
        b.write_batch(&slots, &[0.5, 1.0, 0.25], &mut out);
        // SAFETY: write_batch writes every element (it asserts the length).
        let flat: Vec<f32> = out.iter().map(|v| unsafe { v.assume_init() }).collect();
        assert_eq!(&flat[..9], &[4., 4., 3., 3., 4., 4., 0.5, 1.0, 0.25]);
        let ids = shmrl_proto::wire::read_sampled_slots(&flat, 3, 2);
        let pairs: Vec<(u32, u32)> = ids.iter().map(|s| (s.slot, s.generation)).collect();
        assert_eq!(pairs, vec![(0, 2), (2, 1), (0, 2)]);
    }

    #[test]
    fn restore_puts_back_rows_generations_and_the_write_position() {
        let mut b = RingBuffer::new(3, 2);
        b.insert_rows(&[1., 1., 2., 2., 3., 3., 4., 4.], |_| {});
        let (mut rows, mut generations) = (Vec::new(), Vec::new());
        let (len, next) = b.copy_held_into(&mut rows, &mut generations);
        assert_eq!((len, next), (3, 1));
        assert_eq!(generations, vec![2, 1, 1]);
        let mut c = RingBuffer::new(3, 2);
        c.restore(len, next, b.total_inserted(), &rows, &generations);
        assert_eq!(c.total_inserted(), 4);
        for slot in 0..3 {
            assert_eq!(
                (c.row(slot), c.generation(slot)),
                (b.row(slot), b.generation(slot))
            );
        }
        c.insert_rows(&[5., 5.], |slot| assert_eq!(slot, 1));
        assert_eq!((c.row(1), c.generation(1)), (&[5.0, 5.0][..], 2));
    }

    #[test]
    fn a_batch_drawn_after_the_snapshot_names_no_row_of_the_restored_buffer() {
        let mut b = RingBuffer::new(2, 1);
        b.insert_rows(&[1., 2.], |_| {});
        let (mut rows, mut generations) = (Vec::new(), Vec::new());
        let (len, next) = b.copy_held_into(&mut rows, &mut generations);
        // After the snapshot: slot 0 rewritten, drawn (slot 0, generation 2), then the crash.
        b.insert_rows(&[3.], |_| {});
        let drawn = (0, b.generation(0));
        assert_eq!(drawn, (0, 2));
        let mut restored = RingBuffer::new(2, 1);
        restored.restore(len, next, 2, &rows, &generations);
        restored.move_generations_on();
        // The new life rewrites slot 0 with another row: the late priority must not match it.
        restored.insert_rows(&[4.], |slot| assert_eq!(slot, 0));
        assert_eq!(restored.row(0), &[4.0]);
        assert_ne!(restored.generation(0), drawn.1);
        assert_eq!(
            restored.generation(0),
            2u32.wrapping_add(RESTORED_GENERATION_STEP)
        );
        // Without the move the two would be equal: the case this guards against.
        let mut unmoved = RingBuffer::new(2, 1);
        unmoved.restore(len, next, 2, &rows, &generations);
        unmoved.insert_rows(&[4.], |_| {});
        assert_eq!(unmoved.generation(0), drawn.1);
    }
}

//! A tear-free hand-off of sensor words from one writer (an interrupt handler, a DMA-complete
//! callback, a host link) to the control loop.
//!
//! A reading is several words; a writer that preempts the loop half-way through reading them
//! would otherwise hand it half of one reading and half of the next. [`Mailbox`] is a
//! sequence-counted double buffer: the writer fills the slot the reader is not using and then
//! publishes it, and the reader checks the sequence counter before and after copying. A torn
//! copy is never returned; one writer preemption costs the reader nothing (it still gets the
//! previous complete reading), and only a writer publishing twice during one copy makes it retry.
//!
//! With DMA, let the transfer land in a buffer of its own and publish it from the
//! transfer-complete interrupt: the engine cannot take part in the sequence protocol.
//!
//! The protocol (Boehm's seqlock, over two slots): `seq` is odd while a write is in progress,
//! and the latest complete reading is in slot `(seq / 2) % 2`. A write in progress fills the
//! other slot, so a copy of slot `(s / 2) % 2` started at `seq = s` is intact as long as `seq`
//! has not reached `2 * (s / 2) + 3`, the start of the write after next.

use core::sync::atomic::{AtomicBool, AtomicU32, Ordering, fence};

/// How often [`Mailbox::read`] retries a copy that a writer overran.
pub const READ_ATTEMPTS: usize = 4;

/// `N` words handed from one writer to one reader without tearing.
pub struct Mailbox<const N: usize> {
    seq: AtomicU32,
    published: AtomicBool,
    slots: [[AtomicU32; N]; 2],
}

/// One complete reading.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Snapshot<const N: usize> {
    /// Publications so far (modulo 2^31): tells a fresh reading from the one read last tick.
    pub generation: u32,
    /// The words as published.
    pub words: [u32; N],
}

impl<const N: usize> Snapshot<N> {
    /// Word `k` as an `f32` (its bits); `None` past the end.
    pub fn f32(&self, k: usize) -> Option<f32> {
        self.words.get(k).map(|&w| f32::from_bits(w))
    }
}

impl<const N: usize> Default for Mailbox<N> {
    fn default() -> Self {
        Self::new()
    }
}

impl<const N: usize> Mailbox<N> {
    /// An empty mailbox (a `static` initialiser).
    pub const fn new() -> Self {
        Self {
            seq: AtomicU32::new(0),
            published: AtomicBool::new(false),
            slots: [const { [const { AtomicU32::new(0) }; N] }; 2],
        }
    }

    /// Slot `(seq / 2) % 2`.
    fn slot(&self, seq: u32) -> &[AtomicU32; N] {
        let [even, odd] = &self.slots;
        if seq & 2 == 0 { even } else { odd }
    }

    /// Publish a reading. One writer only: calls must not overlap each other (they may overlap
    /// [`Self::read`] freely).
    pub fn publish(&self, words: &[u32; N]) {
        let seq = self.seq.load(Ordering::Relaxed);
        let writing = seq.wrapping_add(1);
        self.seq.store(writing, Ordering::Relaxed);
        fence(Ordering::Release);
        // `writing` is odd, and `(writing + 1) / 2` names the slot the reader is not using.
        for (cell, &w) in self.slot(writing.wrapping_add(1)).iter().zip(words) {
            cell.store(w, Ordering::Relaxed);
        }
        self.seq.store(seq.wrapping_add(2), Ordering::Release);
        self.published.store(true, Ordering::Release);
    }

    /// [`Self::publish`] of `f32` values.
    pub fn publish_f32(&self, values: &[f32; N]) {
        self.publish(&values.map(f32::to_bits));
    }

    /// The latest complete reading; `None` before the first publication, or when the writer
    /// overran every one of [`READ_ATTEMPTS`] copies.
    pub fn read(&self) -> Option<Snapshot<N>> {
        if !self.published.load(Ordering::Acquire) {
            return None;
        }
        for _ in 0..READ_ATTEMPTS {
            let before = self.seq.load(Ordering::Acquire);
            let complete = before & !1;
            let mut words = [0u32; N];
            for (w, cell) in words.iter_mut().zip(self.slot(complete)) {
                *w = cell.load(Ordering::Relaxed);
            }
            fence(Ordering::Acquire);
            let after = self.seq.load(Ordering::Relaxed);
            if after.wrapping_sub(complete) < 3 {
                return Some(Snapshot { generation: complete / 2, words });
            }
        }
        None
    }
}

/// [`Sensors`](crate::Sensors) over a mailbox of `N` words: the observation's `OBS` values
/// (as `f32` bits), then the proposed action's `N - OBS`. (Both are constants: copies of
/// variable length would pull `memcpy` into the image.) A reading older than `max_stale` ticks (the same
/// generation read again and again) is a sensor fault, as is no reading at all.
pub struct MailboxSensors<'a, const OBS: usize, const N: usize> {
    mailbox: &'a Mailbox<N>,
    max_stale: u32,
    last: Option<u32>,
    stale: u32,
    /// The latest reading's values, which [`crate::Reading`] borrows.
    values: [f32; N],
}

impl<'a, const OBS: usize, const N: usize> MailboxSensors<'a, OBS, N> {
    /// Sensors reading `mailbox`; a reading may be reused for `max_stale` ticks.
    pub fn new(mailbox: &'a Mailbox<N>, max_stale: u32) -> Self {
        Self { mailbox, max_stale, last: None, stale: 0, values: [0.0; N] }
    }
}

impl<const OBS: usize, const N: usize> crate::Sensors for MailboxSensors<'_, OBS, N> {
    fn read(&mut self) -> Option<crate::Reading<'_>> {
        let snap = self.mailbox.read()?;
        if self.last == Some(snap.generation) {
            self.stale = self.stale.saturating_add(1);
            if self.stale > self.max_stale {
                return None;
            }
        } else {
            self.stale = 0;
            self.last = Some(snap.generation);
        }
        for (slot, &w) in self.values.iter_mut().zip(&snap.words) {
            *slot = f32::from_bits(w);
        }
        let (obs, proposed) = self.values.split_at(OBS.min(N));
        Some(crate::Reading { obs, proposed })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn mailbox_sensors_split_the_words_and_fault_on_stale_readings() {
        use crate::Sensors;
        let m = Mailbox::<4>::new();
        let mut sensors = MailboxSensors::<2, 4>::new(&m, 1);
        assert_eq!(sensors.read(), None);
        m.publish_f32(&[1.0, 2.0, 0.5, -0.5]);
        let r = sensors.read().unwrap();
        assert_eq!((r.obs, r.proposed), (&[1.0, 2.0][..], &[0.5, -0.5][..]));
        assert!(sensors.read().is_some(), "one stale tick is allowed");
        assert_eq!(sensors.read(), None, "the second is a fault");
        m.publish_f32(&[3.0, 4.0, 0.0, 0.0]);
        assert_eq!(sensors.read().map(|r| r.obs[0]), Some(3.0));
    }

    #[test]
    fn nothing_before_the_first_publication_then_the_latest() {
        let m = Mailbox::<3>::new();
        assert_eq!(m.read(), None);
        m.publish(&[1, 2, 3]);
        assert_eq!(m.read(), Some(Snapshot { generation: 1, words: [1, 2, 3] }));
        m.publish(&[4, 5, 6]);
        m.publish(&[7, 8, 9]);
        assert_eq!(m.read(), Some(Snapshot { generation: 3, words: [7, 8, 9] }));
    }

    /// A writer stopped half-way through a publication (as an interrupt handler is, seen from
    /// the loop it preempted) leaves the previous complete reading readable, never the mix.
    #[test]
    fn a_write_in_progress_is_never_read() {
        let m = Mailbox::<4>::new();
        m.publish(&[10, 10, 10, 10]);
        // Half of the next publication by hand, in the order `publish` stores.
        let seq = m.seq.load(Ordering::Relaxed);
        m.seq.store(seq + 1, Ordering::Relaxed);
        for cell in m.slot(seq + 2).iter().take(2) {
            cell.store(20, Ordering::Relaxed);
        }
        assert_eq!(m.read(), Some(Snapshot { generation: 1, words: [10; 4] }));
        m.seq.store(seq + 2, Ordering::Release);
        m.slot(seq + 2).iter().for_each(|c| c.store(20, Ordering::Relaxed));
        assert_eq!(m.read().map(|s| s.words), Some([20; 4]));
    }

    /// The counter wraps after 2^32 half-steps; parity and the intact-copy test still hold.
    #[test]
    fn the_sequence_counter_wraps() {
        let m = Mailbox::<2>::new();
        m.seq.store(u32::MAX - 3, Ordering::Relaxed);
        for k in 0..6u32 {
            m.publish(&[k, k]);
            assert_eq!(m.read().map(|s| s.words), Some([k, k]), "publication {k}");
        }
    }

    /// A writer thread hammering publications of all-equal words while the reader copies: every
    /// reading returned is one publication, whole. The same copy without the sequence check
    /// tears within the run, so the check is what keeps it whole.
    #[test]
    fn concurrent_publications_never_tear() {
        use std::sync::atomic::AtomicBool as StopFlag;
        const WORDS: usize = 16;
        let m = Mailbox::<WORDS>::new();
        let stop = StopFlag::new(false);
        let (mut reads, mut torn_unchecked) = (0u64, 0u64);
        std::thread::scope(|s| {
            s.spawn(|| {
                let mut g = 0u32;
                while !stop.load(Ordering::Relaxed) {
                    g = g.wrapping_add(1);
                    m.publish(&[g; WORDS]);
                }
            });
            // Until both have been seen enough, or a bound (on a busy machine the threads only
            // interleave at preemptions, so the unchecked copy is slowed to widen its window).
            let mut rounds = 0u64;
            while (reads < 100_000 || torn_unchecked == 0) && rounds < 2_000_000 {
                rounds += 1;
                if let Some(snap) = m.read() {
                    assert!(snap.words.iter().all(|&w| w == snap.words[0]), "torn reading {:?}", snap.words);
                    reads += 1;
                }
                let slot = m.slot(m.seq.load(Ordering::Relaxed) & !1);
                let mut raw = [0u32; WORDS];
                for (w, cell) in raw.iter_mut().zip(slot) {
                    *w = cell.load(Ordering::Relaxed);
                    (0..20).for_each(|_| std::hint::spin_loop());
                }
                torn_unchecked += u64::from(raw.iter().any(|&w| w != raw[0]));
            }
            stop.store(true, Ordering::Relaxed);
        });
        assert!(reads >= 100_000, "only {reads} readings returned");
        assert!(torn_unchecked > 0, "the unchecked copy never tore: the test would not catch tearing");
    }
}

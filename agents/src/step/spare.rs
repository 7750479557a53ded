//! Replay's spare feeds (issue 13): the sources a replaying agent is subscribed to but does
//! not read now, by dense agent index. The record names only a few of them (the bypass
//! sources of every dead set it goes through, and a replacement's own leaders), so they are
//! a small `Vec` sorted by source: no slot per agent of the team, which cost 8 B·N per
//! agent, 8 B·N² for a thread-mode team (≈ 200 MB at 5 000 agents), replay or not.

use super::feed::Feed;
use crate::ipc::Ticked;

/// Feeds by source (dense index), sorted, at most one per source.
#[derive(Debug, Clone)]
pub struct Spares<T: Ticked>(Vec<(usize, Feed<T>)>);

impl<T: Ticked> Default for Spares<T> {
    fn default() -> Self {
        Self(Vec::new())
    }
}

impl<T: Ticked> Spares<T> {
    fn find(&self, d: usize) -> Result<usize, usize> {
        self.0.binary_search_by_key(&d, |(j, _)| *j)
    }

    /// Whether source `d` has a spare feed.
    pub fn contains(&self, d: usize) -> bool {
        self.find(d).is_ok()
    }

    /// Source `d`'s spare feed.
    pub fn get_mut(&mut self, d: usize) -> Option<&mut Feed<T>> {
        let k = self.find(d).ok()?;
        Some(&mut self.0[k].1)
    }

    /// Keeps `feed` as source `d`'s spare feed (replacing the one it had).
    pub fn insert(&mut self, d: usize, feed: Feed<T>) {
        match self.find(d) {
            Ok(k) => self.0[k].1 = feed,
            Err(k) => self.0.insert(k, (d, feed)),
        }
    }

    /// Takes source `d`'s spare feed out.
    pub fn take(&mut self, d: usize) -> Option<Feed<T>> {
        let k = self.find(d).ok()?;
        Some(self.0.remove(k).1)
    }

    /// The sources with a spare feed, ascending.
    pub fn sources(&self) -> impl Iterator<Item = usize> + '_ {
        self.0.iter().map(|(j, _)| *j)
    }

    /// Every spare feed, by ascending source.
    pub fn feeds_mut(&mut self) -> impl Iterator<Item = &mut Feed<T>> {
        self.0.iter_mut().map(|(_, f)| f)
    }

    /// Every (source, feed), ascending, emptying `self`.
    pub fn drain(&mut self) -> impl Iterator<Item = (usize, Feed<T>)> + '_ {
        self.0.drain(..)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use mlcd_common::wire::JetMsg;

    fn feed(name: &str) -> Feed<JetMsg> {
        Feed::new(name.into(), true)
    }

    #[test]
    fn spares_stay_sorted_one_per_source() {
        let mut s = Spares::default();
        for d in [7, 2, 9, 2, 0] {
            s.insert(d, feed(&format!("agent {d}")));
        }
        assert_eq!(s.sources().collect::<Vec<_>>(), [0, 2, 7, 9]);
        assert!(s.contains(7) && !s.contains(3));
        assert_eq!(s.get_mut(9).map(|f| f.from.clone()).as_deref(), Some("agent 9"));
        assert_eq!(s.take(7).map(|f| f.from), Some("agent 7".to_string()));
        assert!(s.take(7).is_none() && s.get_mut(3).is_none());
        assert_eq!(s.feeds_mut().count(), 3);
        assert_eq!(s.drain().map(|(d, _)| d).collect::<Vec<_>>(), [0, 2, 9]);
        assert_eq!(s.sources().count(), 0);
    }
}

//! A bounded latest-wins queue: pushing into a full queue evicts the oldest item (returned
//! to the caller so it can be counted), so a slow consumer always works on the newest frames.
//! Pushing never blocks (it is called from zenoh's receive callback); popping awaits.

use std::collections::VecDeque;
use std::sync::Mutex;
use tokio::sync::Notify;

/// Bounded latest-wins FIFO shared between one producer callback and one consumer task.
pub struct LatestQueue<T> {
    state: Mutex<State<T>>,
    notify: Notify,
    depth: usize,
}

struct State<T> {
    items: VecDeque<T>,
    closed: bool,
}

/// What a push did.
#[derive(Debug, PartialEq, Eq)]
pub enum Pushed<T> {
    /// Queued without evicting anything.
    Queued,
    /// Queued; the oldest item was evicted.
    Evicted(T),
    /// The queue is closed; the item is handed back.
    Closed(T),
}

impl<T> LatestQueue<T> {
    /// A queue holding at most `depth` items (at least 1).
    pub fn new(depth: usize) -> Self {
        LatestQueue {
            state: Mutex::new(State {
                items: VecDeque::with_capacity(depth.max(1)),
                closed: false,
            }),
            notify: Notify::new(),
            depth: depth.max(1),
        }
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, State<T>> {
        // A panic while holding this lock cannot leave the deque inconsistent; keep going.
        self.state.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Adds `item`, evicting the oldest when full.
    pub fn push(&self, item: T) -> Pushed<T> {
        let out = {
            let mut s = self.lock();
            if s.closed {
                return Pushed::Closed(item);
            }
            let evicted = if s.items.len() >= self.depth {
                s.items.pop_front()
            } else {
                None
            };
            s.items.push_back(item);
            evicted.map_or(Pushed::Queued, Pushed::Evicted)
        };
        self.notify.notify_one();
        out
    }

    /// The oldest item, waiting for one; `None` once the queue is closed and empty.
    pub async fn pop(&self) -> Option<T> {
        loop {
            {
                let mut s = self.lock();
                if let Some(x) = s.items.pop_front() {
                    return Some(x);
                }
                if s.closed {
                    return None;
                }
            }
            self.notify.notified().await;
        }
    }

    /// Refuses further pushes; items already queued can still be popped (drain).
    pub fn close(&self) {
        self.lock().closed = true;
        self.notify.notify_one();
    }

    /// Items waiting.
    pub fn len(&self) -> usize {
        self.lock().items.len()
    }

    /// True when nothing waits.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::Arc;

    #[test]
    fn full_queue_evicts_oldest_and_close_drains() {
        let q = LatestQueue::new(2);
        assert_eq!(q.push(1), Pushed::Queued);
        assert_eq!(q.push(2), Pushed::Queued);
        assert_eq!(q.push(3), Pushed::Evicted(1));
        q.close();
        assert_eq!(q.push(4), Pushed::Closed(4));
        let rt = tokio::runtime::Builder::new_current_thread()
            .build()
            .unwrap();
        rt.block_on(async {
            assert_eq!(q.pop().await, Some(2));
            assert_eq!(q.pop().await, Some(3));
            assert_eq!(q.pop().await, None);
        });
    }

    #[test]
    fn consumer_wakes_for_pushes_from_another_thread() {
        let q = Arc::new(LatestQueue::new(1));
        let rt = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(1)
            .enable_time()
            .build()
            .unwrap();
        let q2 = q.clone();
        let producer = std::thread::spawn(move || {
            let mut evicted = 0;
            for i in 0..1000u32 {
                if let Pushed::Evicted(_) = q2.push(i) {
                    evicted += 1;
                }
            }
            q2.close();
            evicted
        });
        let got = rt.block_on(async {
            let mut got = Vec::new();
            while let Some(x) = q.pop().await {
                got.push(x);
            }
            got
        });
        let evicted = producer.join().unwrap();
        // Every item is either consumed or counted as evicted, order is kept, last one wins.
        assert_eq!(got.len() + evicted, 1000);
        assert!(got.windows(2).all(|w| w[0] < w[1]));
        assert_eq!(got.last(), Some(&999));
    }
}

//! The edge's join: runs two pieces of the pipeline's work on two threads.

/// A [`specfuse_core::pipeline::Join`] that runs `a` on a scoped thread and `b` on the
/// calling one.
pub fn threads(a: &mut (dyn FnMut() + Send), b: &mut (dyn FnMut() + Send)) {
    std::thread::scope(|s| {
        s.spawn(a);
        b();
    });
}

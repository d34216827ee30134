"""The back-end of the real-time system: incremental semantic completion (DESIGN.md section 5).

Two parties share the work. The map owner (the one thread that calls Taichi, the caller of
`SCFusion.integrate`) runs `scheduler.CompletionScheduler`; the completion worker runs torch only,
on numpy arrays: in processes of their own (`worker_process.ProcessCompletionWorker`, several behind
one interface as `worker_process.ProcessWorkerPool`, pipeline.worker_processes; the default for the
config's network: Taichi's launches hold Python's lock, which stalls a worker thread) or as a
thread (`worker.CompletionWorker`; pipeline.worker). Per due box:

    owner:  cover_frustum + measure_staleness -> DueQueue (most stale first)
    owner:  pop_still_due -> extract_submap ------------- NetworkJob ---->  worker: Completer.complete
    owner:  fuse_submap (stamp = extraction frame) <----- NetworkDone ----
    owner:  read_crf_snapshot --------------------------- CRFJob -------->  worker: crf.regularize
    owner:  write_back_crf (skips voxels changed since) <- CRFDone -------

Modules: `messages` (what crosses the queues), `worker` (the torch thread, and the job code both
kinds run), `worker_process` (the same in a child process), `worker_child` (that process's entry
point: a fresh interpreter, never the caller's `__main__`), `worker_serve` (that process's job
loop, once set up), `framing` (what crosses its pipes), `floor` (the floor
height for sub-map bottoms, cached), `scheduler` (the owner's side), `stats` (counts, lag and the
latency trace, and `CompletionStatus`: whether completion works).

Sharing the cores: the worker runs config.pipeline.torch_threads torch threads (default 1) at nice
+config.pipeline.worker_niceness (default 19), and Taichi uses all cores (pipeline.taichi_threads
0): whenever the front-end has work, the scheduler gives it the cores and the worker waits. On the
loaded 2-core machine this beat Taichi on one thread, and a worker at normal priority dropped
frames (docs/RESULTS.md, "Real-time system"). Worker processes are also in SCHED_IDLE
(pipeline.worker_sched_idle): two of them niced only pushed the front-end's p95 to the frame
budget (docs/RESULTS.md, "Completion throughput: worker processes").
"""

//! The threads the library starts (the inference thread of `MOSAIC_INFERENCE_THREAD`, the
//! adaptation thread of `adapt_checkpoint`) take the CPU affinity of the thread that opens the
//! pipeline, and run at nice 10, below it: a C caller that pins its own thread before
//! `mosaic_pipeline_open` pins the library's threads with it. Read back from `/proc` (Linux).
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]
#![cfg(target_os = "linux")]

use std::path::Path;

/// (CPUs allowed, nice) of this process's threads named `name`.
fn threads_named(name: &str) -> Vec<(String, i64)> {
    let mut found = Vec::new();
    for task in std::fs::read_dir("/proc/self/task").unwrap() {
        let dir = task.unwrap().path();
        let Ok(comm) = std::fs::read_to_string(dir.join("comm")) else { continue };
        if comm.trim() != name {
            continue;
        }
        let status = std::fs::read_to_string(dir.join("status")).unwrap();
        let cpus = status.lines().find_map(|l| l.strip_prefix("Cpus_allowed_list:")).unwrap().trim().to_string();
        // /proc/<tid>/stat: the nice value is the 19th field, counted after the `(comm)` field.
        let stat = std::fs::read_to_string(dir.join("stat")).unwrap();
        let after = &stat[stat.rfind(')').unwrap() + 2..];
        let nice: i64 = after.split(' ').nth(16).unwrap().parse().unwrap();
        found.push((cpus, nice));
    }
    found
}

#[test]
fn library_threads_inherit_the_opening_threads_cpu_and_run_at_nice_10() {
    let repo = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let bundle = repo.join("models/mosaic-v1");
    let cpu = *mosaic_sched::allowed_cpus().last().unwrap();
    let ckpt = std::env::temp_dir().join(format!("mosaic-capi-threads-{}.ckpt", std::process::id()));
    let ckpt_in = ckpt.clone();
    std::thread::spawn(move || {
        mosaic_sched::pin_current_thread(&[cpu]).unwrap();
        let worker = mosaic_edge::Options {
            flags: mosaic_edge::MOSAIC_INFERENCE_THREAD,
            ..mosaic_edge::Options::new(&bundle, "drone")
        };
        let online =
            mosaic_edge::Options { adapt_checkpoint: Some(ckpt_in), ..mosaic_edge::Options::new(&bundle, "drone") };
        let (_a, _b) = (mosaic_edge::open(&worker).unwrap(), mosaic_edge::open(&online).unwrap());
        // The set-up runs first on each new thread; give both a moment.
        std::thread::sleep(std::time::Duration::from_millis(300));
        for name in ["mosaic-infer", "mosaic-adapt"] {
            let threads = threads_named(name);
            eprintln!("{name}: {threads:?} (the opening thread pinned to CPU {cpu})");
            assert_eq!(threads, vec![(cpu.to_string(), 10)], "{name}");
        }
    })
    .join()
    .unwrap();
    let _ = std::fs::remove_file(&ckpt);
}

//! The pipeline's Ray executor on a one-node Ray cluster this test starts (loopback address, its
//! own port and temp directory; stopped at the end): a smoke pipeline over 2 seeds with 2
//! baselines writes the same results as the local executor; a worker killed in the middle of a
//! training stage is retried, the stage resumes from its checkpoint and the results are still
//! the same; a failing stage stops the pipeline with its error, keeps the finished stages, and a
//! second run continues from them to the same results.
//!
//! Needs the project's Python environment with Ray (`bash scripts/python-env.sh ray`, which
//! `.ci/test` runs), or ADVEX_PYTHON naming a Python that has Ray.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn python() -> PathBuf {
    match std::env::var_os("ADVEX_PYTHON") {
        Some(p) => PathBuf::from(p),
        None => Path::new(env!("CARGO_MANIFEST_DIR")).join("../.venv/bin/python"),
    }
}

/// Ray's variable naming the token file of the cluster a process talks to.
const TOKEN_PATH_VAR: &str = "RAY_AUTH_TOKEN_PATH";

/// A one-node cluster; `ray stop` at the end, even when the test fails.
struct Cluster {
    ray: PathBuf,
    address: String,
    /// The cluster's own token file ([`TOKEN_PATH_VAR`] of everything that talks to it):
    /// `ray start` in token mode does not create one, and a machine need not have
    /// `~/.ray/auth_token`.
    token: String,
}

impl Cluster {
    fn start(temp: &Path) -> Cluster {
        let python = python();
        assert!(
            python.exists(),
            "{} does not exist: create the project's Python environment with `bash scripts/python-env.sh ray`",
            python.display()
        );
        let ray = python.with_file_name("ray");
        let port = std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
        std::fs::create_dir_all(temp).unwrap();
        let token = temp.join("auth_token");
        std::fs::write(&token, random_token()).unwrap();
        let token = token.to_str().expect("a UTF-8 temp path").to_owned();
        let out = Command::new(&ray)
            .args(["start", "--head", "--node-ip-address", "127.0.0.1", "--port", &port.to_string()])
            .args(["--num-cpus", "2", "--include-dashboard", "false", "--disable-usage-stats"])
            .arg("--temp-dir")
            .arg(temp)
            // The cluster listens on every interface: only holders of the token may use it.
            .env("RAY_AUTH_MODE", "token")
            .env(TOKEN_PATH_VAR, &token)
            .output()
            .expect("ray start runs");
        assert!(out.status.success(), "ray start failed:\n{}", String::from_utf8_lossy(&out.stderr));
        Cluster { ray, address: format!("127.0.0.1:{port}"), token }
    }

    /// The environment of a pipeline run on this cluster.
    fn env(&self) -> (&'static str, &str) {
        (TOKEN_PATH_VAR, &self.token)
    }
}

/// 256 random bits in hex, the form of the tokens `ray get-auth-token --generate` writes.
fn random_token() -> String {
    use std::io::Read;
    let mut bytes = [0u8; 32];
    std::fs::File::open("/dev/urandom").and_then(|mut f| f.read_exact(&mut bytes)).expect("/dev/urandom reads");
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

impl Drop for Cluster {
    fn drop(&mut self) {
        let _ = Command::new(&self.ray).args(["stop", "--force"]).env(TOKEN_PATH_VAR, &self.token).output();
    }
}

fn pipeline(out: &Path, extra: &[&str], env: &[(&str, &str)]) -> Output {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_host-trainer"));
    cmd.args(["pipeline", "--env", "nav1", "--budget", "smoke", "--seeds", "2", "--seed", "7"])
        .args(["--baselines", "lr,rcpo", "--out"])
        .arg(out)
        .args(extra)
        .env("ADVEX_PYTHON", python())
        .env("RAY_AUTH_MODE", "token");
    for (k, v) in env {
        cmd.env(k, v);
    }
    cmd.output().expect("host-trainer runs")
}

fn succeeded(out: &Output) -> String {
    let stderr = String::from_utf8_lossy(&out.stderr).into_owned();
    assert!(out.status.success(), "the pipeline failed:\n{stderr}");
    stderr
}

/// Every file under `dir` but the Ray executor's own, by relative path, with what depends on
/// the clock taken out: the report's header and stage times, the `wall_s`, `elapsed_s` and
/// `stage_s` fields of JSON files, the `wall_time_s` column of CSV files and the wall time of
/// the explanation page.
fn contents(dir: &Path) -> BTreeMap<String, Vec<u8>> {
    fn walk(root: &Path, dir: &Path, files: &mut BTreeMap<String, Vec<u8>>) {
        for entry in std::fs::read_dir(dir).unwrap() {
            let path = entry.unwrap().path();
            let rel = path.strip_prefix(root).unwrap().to_string_lossy().into_owned();
            if rel == "ray" {
                continue;
            }
            if path.is_dir() {
                walk(root, &path, files);
            } else {
                files.insert(rel, without_times(&path, std::fs::read(&path).unwrap()));
            }
        }
    }
    let mut files = BTreeMap::new();
    walk(dir, dir, &mut files);
    files
}

fn without_times(path: &Path, bytes: Vec<u8>) -> Vec<u8> {
    fn strip(v: &mut serde_json::Value) {
        match v {
            serde_json::Value::Object(map) => {
                for key in ["wall_s", "elapsed_s", "stage_s"] {
                    map.remove(key);
                }
                map.values_mut().for_each(strip);
            }
            serde_json::Value::Array(items) => items.iter_mut().for_each(strip),
            _ => {}
        }
    }
    let name = path.file_name().unwrap().to_string_lossy();
    let text = || String::from_utf8(bytes.clone()).unwrap();
    if name == "report.md" {
        let t = text();
        let (from, to) = (t.find("## The shield").unwrap(), t.find("## Stage times").unwrap());
        return t.as_bytes()[from..to].to_vec();
    }
    if name.ends_with(".json") {
        let mut v: serde_json::Value = serde_json::from_slice(&bytes).unwrap();
        strip(&mut v);
        return v.to_string().into_bytes();
    }
    if name.ends_with(".csv") {
        let t = text();
        let header: Vec<&str> = t.lines().next().unwrap_or("").split(',').collect();
        if let Some(col) = header.iter().position(|h| *h == "wall_time_s") {
            let kept: Vec<String> = t
                .lines()
                .map(|l| {
                    l.split(',').enumerate().filter(|(k, _)| *k != col).map(|(_, c)| c).collect::<Vec<_>>().join(",")
                })
                .collect();
            return kept.join("\n").into_bytes();
        }
    }
    if name.ends_with(".html") {
        let t = text();
        if let Some(at) = t.find("Wall time ") {
            return t.as_bytes()[..at].to_vec();
        }
    }
    bytes
}

fn assert_same(local: &BTreeMap<String, Vec<u8>>, dir: &Path, what: &str) {
    let ray = contents(dir);
    let names = |m: &BTreeMap<String, Vec<u8>>| m.keys().cloned().collect::<Vec<_>>();
    assert_eq!(names(local), names(&ray), "{what}: the executors wrote different files");
    for (name, bytes) in local {
        assert!(ray[name] == *bytes, "{what}: {name} differs from the local executor's");
    }
}

fn driver_result(out: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(out.join("ray/result.json")).unwrap()).unwrap()
}

#[test]
fn the_ray_executor_writes_what_the_local_one_does_through_a_dead_worker_and_a_failed_stage() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("pipeline");
    // Every executor writes into the same directory (the model file names the runs' paths).
    succeeded(&pipeline(&out, &[], &[]));
    let local = contents(&out);
    assert!(local.contains_key("seed-8/baselines/rcpo/best.safetensors") && local.contains_key("report.md"));
    std::fs::remove_dir_all(&out).unwrap();

    let cluster = Cluster::start(&tmp.path().join("ray"));
    let on_ray = ["--executor", "ray", "--ray-address", cluster.address.as_str()];
    let stderr = succeeded(&pipeline(&out, &on_ray, &[cluster.env()]));
    assert!(stderr.contains("ray: 26/26 stages done"), "no progress of the graph:\n{stderr}");
    assert_same(&local, &out, "ray");
    let result = driver_result(&out);
    assert_eq!(result["stages"].as_array().unwrap().len(), 26);
    std::fs::remove_dir_all(&out).unwrap();

    // The worker running seed 7's task policy dies once a complete checkpoint is on disk.
    let kill = format!("seed-7/task {}", out.join("seed-7/task/checkpoints/ep-*/progress.json").display());
    succeeded(&pipeline(&out, &on_ray, &[cluster.env(), ("ADVEX_RAY_KILL_WORKER", &kill)]));
    assert_same(&local, &out, "ray with a dead worker");
    let result = driver_result(&out);
    let task = result["stages"].as_array().unwrap().iter().find(|s| s["id"] == "seed-7/task").unwrap();
    assert_eq!(task["attempts"], 2, "the killed stage was not retried: {task}");
    let log = std::fs::read_to_string(out.join("ray/logs/seed-7-task.log")).unwrap();
    assert_eq!(log.matches("== seed-7/task").count(), 2, "{log}");
    std::fs::remove_dir_all(&out).unwrap();

    // Seed 7's sweep cannot write its directory: the pipeline stops with that stage's error.
    std::fs::create_dir_all(out.join("seed-7/safety")).unwrap();
    let blocker = out.join("seed-7/safety/sensitivity");
    std::fs::write(&blocker, "not a directory").unwrap();
    let failed = pipeline(&out, &on_ray, &[cluster.env()]);
    let stderr = String::from_utf8_lossy(&failed.stderr);
    assert!(!failed.status.success(), "the pipeline went through a failed stage:\n{stderr}");
    // (Any of the sweep's parts may be the first to fail.)
    for needle in ["stage seed-7/sweep-", "failed (exit status 1)", "sensitivity", "Every finished stage is kept"] {
        assert!(stderr.contains(needle), "the error lacks `{needle}`:\n{stderr}");
    }
    assert!(!out.join("report.md").exists(), "a report was written after a failure");
    for kept in ["seed-7/task/best.safetensors", "seed-7/adversary/best.safetensors", "seed-7/safety/best.safetensors"]
    {
        assert!(out.join(kept).exists(), "a finished stage's {kept} is gone");
    }
    std::fs::remove_file(&blocker).unwrap();
    succeeded(&pipeline(&out, &on_ray, &[cluster.env()]));
    assert_same(&local, &out, "ray after a failed stage");
}

//! `mlcd host` daemons on 127.0.0.1 for the plain hosts tests (tests/tests/hosts.rs,
//! tests/tests/hosts_faults.rs): each on a free port with its own iceoryx2 base directory, so
//! only zenoh carries samples and commands between the broker and the hosts. (The
//! separate-hosts variant, network namespaces with a private /dev/shm, is [`crate::netns`].)

use crate::{mlcd, tempdir};
use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

/// A free TCP port on loopback (bound, then released for the daemon).
pub fn free_port() -> u16 {
    let l = std::net::TcpListener::bind("127.0.0.1:0").expect("bind a free port");
    l.local_addr().expect("local address").port()
}

/// One `mlcd host` daemon on 127.0.0.1 with its own namespace base directory; dropped, it gets
/// SIGTERM (and SIGKILL after 10 s).
pub struct Host {
    /// Its `--name`.
    pub name: String,
    /// Its `--listen` endpoint, `tcp/127.0.0.1:PORT`.
    pub endpoint: String,
    child: Child,
    /// Its `MLCD_IPC_DIR`.
    pub ipc: tempfile::TempDir,
}

impl Host {
    /// Starts daemon `name` with the extra environment `env`; returns once it listens.
    pub fn start(name: &str, env: &[(&str, &str)]) -> Self {
        Self::start_with(name, env, tempdir())
    }

    /// [`Host::start`] with a given base directory.
    pub fn start_with(name: &str, env: &[(&str, &str)], ipc: tempfile::TempDir) -> Self {
        Self::start_logged(name, env, ipc, Stdio::null())
    }

    /// [`Host::start_with`] with the daemon's stderr sent to `stderr`.
    pub fn start_logged(name: &str, env: &[(&str, &str)], ipc: tempfile::TempDir, stderr: Stdio) -> Self {
        Self::launch(name, env, ipc, stderr, false)
    }

    /// [`Host::start`] in a process group of its own (led by the daemon), for
    /// [`Host::kill_group`].
    pub fn start_grouped(name: &str) -> Self {
        Self::launch(name, &[], tempdir(), Stdio::null(), true)
    }

    fn launch(name: &str, env: &[(&str, &str)], ipc: tempfile::TempDir, stderr: Stdio, grouped: bool) -> Self {
        let endpoint = format!("tcp/127.0.0.1:{}", free_port());
        let mut c = Command::new(mlcd());
        if grouped {
            std::os::unix::process::CommandExt::process_group(&mut c, 0);
        }
        c.args(["host", "--name", name, "--listen", &endpoint])
            .env("MLCD_IPC_DIR", ipc.path())
            .stdout(Stdio::piped())
            .stderr(stderr);
        for (k, v) in env {
            c.env(k, v);
        }
        let mut child = c.spawn().expect("start mlcd host");
        // It prints one line once it listens.
        let out = child.stdout.take().expect("stdout");
        let mut line = String::new();
        BufReader::new(out).read_line(&mut line).expect("the daemon's first line");
        assert!(line.contains("listening on"), "mlcd host said {line:?}");
        Host { name: name.into(), endpoint, child, ipc }
    }

    /// The daemon's pid.
    pub fn pid(&self) -> u32 {
        self.child.id()
    }

    /// SIGKILL: its nodes die with it (PR_SET_PDEATHSIG).
    pub fn kill(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }

    /// SIGKILL to the daemon's whole process group (started by [`Host::start_grouped`]):
    /// the daemon and every process of the group at once, as a shell's job control or a
    /// test harness killing a process tree does. The parts' sentinels lead groups of their
    /// own, so they live to clean up.
    pub fn kill_group(&mut self) {
        // SAFETY: kill(2) on the process group this test started (its pgid is the daemon's pid).
        unsafe { libc::kill(-(self.child.id() as libc::pid_t), libc::SIGKILL) };
        let _ = self.child.wait();
    }
}

impl Drop for Host {
    fn drop(&mut self) {
        // SAFETY: kill(2) on the daemon this test started.
        unsafe { libc::kill(self.child.id() as libc::pid_t, libc::SIGTERM) };
        let t0 = Instant::now();
        while self.child.try_wait().ok().flatten().is_none() && t0.elapsed() < Duration::from_secs(10) {
            std::thread::sleep(Duration::from_millis(20));
        }
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// Writes `dir/hosts.toml`: the placement and one `[[hosts]]` table per daemon.
pub fn hosts_file(dir: &Path, placement: &str, hosts: &[&Host]) -> PathBuf {
    let mut t = format!("placement = \"{placement}\"\n");
    for h in hosts {
        t += &format!("[[hosts]]\nname = \"{}\"\nendpoint = \"{}\"\n", h.name, h.endpoint);
    }
    let p = dir.join("hosts.toml");
    std::fs::write(&p, t).expect("write the hosts file");
    p
}

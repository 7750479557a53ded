//! Hosts that really are separate, on one machine (issue 15): a [`TestHost`] is a network
//! namespace of its own, joined to the other test hosts of this process by a veth pair on a
//! private bridge, and a mount namespace whose `/dev/shm`, `/tmp/mlcd-ipc` and
//! `/tmp/iceoryx2` are private tmpfs mounts — so no iceoryx2 segment, socket or lock file is
//! shared between hosts, and only the network passes between them.
//!
//! Layout (N is the process's subnet, allocated under a file lock so that concurrent test
//! processes never share one):
//! ```text
//!  root namespace:  bridge mlcdbr<pid> 10.231.N.1/24   ← relays in the test process listen here
//!                     ├── veth mlv<N>h<k>  ⇄  eth0 10.231.N.(10+k)/24  in netns mlcd-<test>-<name>-<pid>
//!                     └── …
//! ```
//! The bridge has no uplink and no route leaves 10.231.N.0/24, so no packet leaves the machine.
//!
//! Every host has a *holder*: a `sleep` started with
//! `ip netns exec NS unshare --mount --propagation private sh -c 'mount -t tmpfs … && exec sleep'`.
//! Commands run in the host through `nsenter --target HOLDER --mount --net`, so they all see
//! the same private mounts; [`TestHost::shm_files`] reads `/proc/HOLDER/root/dev/shm`. The
//! processes of a host are those whose network namespace is the host's ([`TestHost::pids`]),
//! which includes grandchildren (the nodes a daemon starts); `Drop` SIGKILLs them all, deletes
//! the namespace and the veth (waiting until they are gone) and, with the last host of the
//! process, the bridge — also when the test panics. The rest of `/tmp` stays shared, so a test
//! can pass files (scenarios, output directories) in and read results out.
//!
//! It needs root, iproute2 (`ip`) and util-linux (`unshare`, `nsenter`); when it cannot set
//! a host up, [`TestHost::new`] panics saying what it needs and what failed (a test fails, it
//! does not skip).

use std::ffi::OsStr;
use std::net::Ipv4Addr;
use std::os::unix::fs::MetadataExt;
use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::sync::Mutex;
use std::time::{Duration, Instant};

/// What the harness needs, said by every failure to set a host up.
pub const NEEDS: &str = "the separate-hosts tests need root (CAP_NET_ADMIN, CAP_SYS_ADMIN), iproute2 (`ip`) and \
                         util-linux (`unshare`, `nsenter`)";

/// The first two octets of every address the harness makes: 10.231.N.0/24 per test process.
pub const PREFIX: [u8; 2] = [10, 231];

/// The bridge of this process: its subnet and how many hosts use it.
struct Bridge {
    name: String,
    subnet: u8,
    users: usize,
    next_host: u32,
}

static BRIDGE: Mutex<Option<Bridge>> = Mutex::new(None);

fn lock_bridge() -> std::sync::MutexGuard<'static, Option<Bridge>> {
    BRIDGE.lock().unwrap_or_else(|p| p.into_inner())
}

/// Runs a command to completion; `Err` with its stderr when it fails.
fn sh(program: &str, args: &[&str]) -> Result<String, String> {
    let o = Command::new(program)
        .args(args)
        .stdin(Stdio::null())
        .output()
        .map_err(|e| format!("`{program} {}` did not start: {e}", args.join(" ")))?;
    if o.status.success() {
        Ok(String::from_utf8_lossy(&o.stdout).into_owned())
    } else {
        Err(format!(
            "`{program} {}` failed ({}): {}",
            args.join(" "),
            o.status,
            String::from_utf8_lossy(&o.stderr).trim()
        ))
    }
}

fn ip(args: &[&str]) -> Result<String, String> {
    sh("ip", args)
}

fn alive(pid: i32) -> bool {
    // SAFETY: kill with signal 0 only checks that the process exists.
    unsafe { libc::kill(pid, 0) == 0 || std::io::Error::last_os_error().raw_os_error() == Some(libc::EPERM) }
}

/// A sanitised piece of a namespace name (letters, digits, `_`), at most `max` characters.
fn clean(s: &str, max: usize) -> String {
    let c: String = s.chars().map(|c| if c.is_ascii_alphanumeric() { c } else { '_' }).collect();
    c.chars().take(max).collect()
}

/// Deletes what dead test processes left behind (namespaces `mlcd-…-<pid>` and bridges
/// `mlcdbr<pid>` whose process is gone): a SIGKILLed test cannot run its `Drop`.
fn sweep_dead() {
    if let Ok(list) = ip(&["netns", "list"]) {
        for name in list.lines().filter_map(|l| l.split_whitespace().next()) {
            let Some(rest) = name.strip_prefix("mlcd-") else { continue };
            let Some(pid) = rest.rsplit('-').next().and_then(|p| p.parse::<i32>().ok()) else { continue };
            if !alive(pid) {
                let _ = ip(&["netns", "del", name]);
            }
        }
    }
    if let Ok(list) = ip(&["-o", "link", "show", "type", "bridge"]) {
        for l in list.lines() {
            let Some(name) = l.split(':').nth(1).map(str::trim) else { continue };
            let Some(pid) = name.strip_prefix("mlcdbr").and_then(|p| p.parse::<i32>().ok()) else { continue };
            if !alive(pid) {
                let _ = ip(&["link", "del", name]);
            }
        }
    }
}

/// Creates this process's bridge on a free 10.231.N.0/24 (under a file lock shared by all
/// test processes of the machine).
fn create_bridge() -> Result<Bridge, String> {
    let lock_path = "/run/mlcd-netns.lock";
    let lock = std::fs::OpenOptions::new()
        .create(true)
        .truncate(false)
        .write(true)
        .open(lock_path)
        .map_err(|e| format!("unable to open {lock_path}: {e}"))?;
    use std::os::fd::AsRawFd;
    // SAFETY: flock on a descriptor we own; released when `lock` is closed.
    if unsafe { libc::flock(lock.as_raw_fd(), libc::LOCK_EX) } != 0 {
        return Err(format!("unable to lock {lock_path}: {}", std::io::Error::last_os_error()));
    }
    sweep_dead();
    let used = ip(&["-o", "-4", "addr", "show"])?;
    let taken = |n: u8| used.contains(&format!(" {}.{}.{n}.", PREFIX[0], PREFIX[1]));
    let subnet = (1..=254u8).find(|&n| !taken(n)).ok_or("no free 10.231.N.0/24 subnet is left")?;
    let name = format!("mlcdbr{}", std::process::id());
    let addr = format!("{}.{}.{subnet}.1/24", PREFIX[0], PREFIX[1]);
    let _ = ip(&["link", "del", &name]);
    ip(&["link", "add", &name, "type", "bridge"])?;
    let up = ip(&["addr", "add", &addr, "dev", &name]).and_then(|_| ip(&["link", "set", &name, "up"]));
    if let Err(e) = up {
        let _ = ip(&["link", "del", &name]);
        return Err(e);
    }
    drop(lock);
    Ok(Bridge { name, subnet, users: 0, next_host: 1 })
}

/// A process started in a host; SIGKILLed and reaped when dropped.
#[derive(Debug)]
pub struct HostProcess {
    child: Option<Child>,
    pid: i32,
}

impl HostProcess {
    /// Its process id (the program itself: `nsenter` execs it, it does not fork).
    pub fn id(&self) -> i32 {
        self.pid
    }
    /// SIGKILLs it (no-op if it already ended) and reaps it.
    pub fn kill(&mut self) {
        if let Some(c) = self.child.as_mut() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
    /// Sends `signal` (e.g. `libc::SIGTERM`) unless it was reaped.
    pub fn signal(&mut self, signal: i32) {
        if self.try_wait().is_none() {
            // SAFETY: a signal to our own child, not reaped yet (so its pid is not reused).
            unsafe {
                libc::kill(self.pid, signal);
            }
        }
    }
    /// Its standard output (piped by [`TestHost::spawn`]), to read while it runs; afterwards
    /// [`HostProcess::wait_output`] has none.
    pub fn take_stdout(&mut self) -> Option<std::process::ChildStdout> {
        self.child.as_mut().and_then(|c| c.stdout.take())
    }
    /// Reads its standard output until a line contains `needle`, up to `timeout`; the lines
    /// read so far, or `Err` with them when the line did not come (it ended, or time ran out).
    /// The rest of the output is drained in the background (so it never blocks on a full pipe).
    pub fn wait_for_line(&mut self, needle: &str, timeout: Duration) -> Result<Vec<String>, Vec<String>> {
        use std::io::BufRead;
        let Some(out) = self.take_stdout() else { return Err(Vec::new()) };
        let (tx, rx) = std::sync::mpsc::channel();
        std::thread::spawn(move || {
            for line in std::io::BufReader::new(out).lines() {
                let Ok(line) = line else { break };
                if tx.send(line).is_err() {
                    // Nobody listens any more: keep draining.
                    continue;
                }
            }
        });
        let (t0, mut seen) = (Instant::now(), Vec::new());
        loop {
            let left = timeout.saturating_sub(t0.elapsed());
            match rx.recv_timeout(left) {
                Ok(line) => {
                    let hit = line.contains(needle);
                    seen.push(line);
                    if hit {
                        return Ok(seen);
                    }
                }
                Err(_) => return Err(seen),
            }
        }
    }
    /// Whether it has ended (reaping it if so), without waiting.
    pub fn try_wait(&mut self) -> Option<std::process::ExitStatus> {
        self.child.as_mut().and_then(|c| c.try_wait().ok().flatten())
    }
    /// Waits up to `timeout` for it to end and returns its output (stdout and stderr are
    /// piped by [`TestHost::spawn`]); `None` (and it is SIGKILLed) when it did not end in time.
    pub fn wait_output(mut self, timeout: Duration) -> Option<Output> {
        let t0 = Instant::now();
        while self.try_wait().is_none() {
            if t0.elapsed() > timeout {
                self.kill();
                return None;
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        self.child.take().and_then(|c| c.wait_with_output().ok())
    }
}

impl Drop for HostProcess {
    fn drop(&mut self) {
        self.kill();
    }
}

/// A separate host on this machine: own network namespace, veth to the test bridge, private
/// `/dev/shm` (see the module documentation).
#[derive(Debug)]
pub struct TestHost {
    name: String,
    netns: String,
    veth: String,
    addr: Ipv4Addr,
    gateway: Ipv4Addr,
    holder: Option<Child>,
    holder_pid: i32,
    net_inode: u64,
}

impl TestHost {
    /// Makes the host `name` (letters, digits, `-`), or panics saying what it needs.
    pub fn new(name: &str) -> TestHost {
        match TestHost::try_new(name) {
            Ok(h) => h,
            Err(e) => panic!("unable to set up the test host {name:?}: {e}\n  ({NEEDS})"),
        }
    }

    /// Makes the host `name`: the namespace `mlcd-<test>-<name>-<pid>` (`<test>`: the current
    /// thread's name, i.e. the test's), its veth on this process's bridge, its holder.
    pub fn try_new(name: &str) -> Result<TestHost, String> {
        let (subnet, k, bridge) = {
            let mut g = lock_bridge();
            if g.is_none() {
                *g = Some(create_bridge()?);
            }
            let b = g.as_mut().ok_or("no bridge")?;
            if b.next_host > 240 {
                return Err("more than 240 hosts in one test process".into());
            }
            b.users += 1;
            let k = b.next_host;
            b.next_host += 1;
            (b.subnet, k, b.name.clone())
        };
        let test = std::thread::current().name().map(|n| clean(n.rsplit("::").next().unwrap_or(n), 40));
        let netns =
            format!("mlcd-{}-{}-{}", test.unwrap_or_else(|| "test".into()), clean(name, 20), std::process::id());
        let veth = format!("mlv{subnet}h{k}");
        let addr = Ipv4Addr::new(PREFIX[0], PREFIX[1], subnet, (10 + k) as u8);
        let gateway = Ipv4Addr::new(PREFIX[0], PREFIX[1], subnet, 1);
        let mut host =
            TestHost { name: name.to_string(), netns, veth, addr, gateway, holder: None, holder_pid: 0, net_inode: 0 };
        // From here on, Drop undoes whatever was made.
        host.set_up(&bridge)?;
        Ok(host)
    }

    fn set_up(&mut self, bridge: &str) -> Result<(), String> {
        let (ns, veth) = (self.netns.clone(), self.veth.clone());
        let _ = ip(&["netns", "del", &ns]);
        ip(&["netns", "add", &ns])?;
        ip(&["link", "add", &veth, "type", "veth", "peer", "name", "eth0", "netns", &ns])?;
        ip(&["link", "set", &veth, "master", bridge, "up"])?;
        ip(&["-n", &ns, "addr", "add", &format!("{}/24", self.addr), "dev", "eth0"])?;
        ip(&["-n", &ns, "link", "set", "eth0", "up"])?;
        ip(&["-n", &ns, "link", "set", "lo", "up"])?;
        self.net_inode =
            std::fs::metadata(format!("/run/netns/{ns}")).map_err(|e| format!("/run/netns/{ns}: {e}"))?.ino();
        // The mount points of the private tmpfs mounts must exist (in the shared /tmp).
        for d in ["/tmp/mlcd-ipc", "/tmp/iceoryx2"] {
            std::fs::create_dir_all(d).map_err(|e| format!("unable to create {d}: {e}"))?;
        }
        let script =
            "mount -t tmpfs -o mode=1777 mlcd-shm /dev/shm && mount -t tmpfs -o mode=1777 mlcd-ipc /tmp/mlcd-ipc \
                      && mount -t tmpfs -o mode=1777 mlcd-iox /tmp/iceoryx2 && echo ready && exec sleep 100000";
        let mut cmd = Command::new("ip");
        cmd.args(["netns", "exec", &ns, "unshare", "--mount", "--propagation", "private", "--", "sh", "-c", script]);
        cmd.stdin(Stdio::null()).stdout(Stdio::piped()).stderr(Stdio::piped());
        // SAFETY: prctl is async-signal-safe: the holder dies with the test process.
        unsafe {
            cmd.pre_exec(|| {
                libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGKILL as libc::c_ulong, 0, 0, 0);
                Ok(())
            });
        }
        let mut holder = cmd.spawn().map_err(|e| format!("`ip netns exec {ns} unshare …` did not start: {e}"))?;
        self.holder_pid = holder.id() as i32;
        let out = holder.stdout.take();
        self.holder = Some(holder);
        let mut line = String::new();
        if let Some(out) = out {
            use std::io::BufRead;
            let _ = std::io::BufReader::new(out).read_line(&mut line);
        }
        if line.trim() != "ready" {
            let err = match self.holder.take() {
                Some(h) => {
                    h.wait_with_output().map(|o| String::from_utf8_lossy(&o.stderr).into_owned()).unwrap_or_default()
                }
                None => String::new(),
            };
            return Err(format!("the mount namespace of {ns} could not be set up: {}", err.trim()));
        }
        Ok(())
    }

    /// The host's name.
    pub fn name(&self) -> &str {
        &self.name
    }
    /// Its network namespace (`ip netns` name).
    pub fn netns(&self) -> &str {
        &self.netns
    }
    /// The root-namespace end of its veth (what [`TestHost::link_down`] sets down).
    pub fn veth(&self) -> &str {
        &self.veth
    }
    /// Its address (on `eth0` in its namespace), 10.231.N.(10+k).
    pub fn addr(&self) -> Ipv4Addr {
        self.addr
    }
    /// The bridge's address in the root namespace, 10.231.N.1: reachable from every host, so a
    /// [`crate::relay::Relay`] in the test process listens there.
    pub fn gateway(&self) -> Ipv4Addr {
        self.gateway
    }
    /// `tcp/ADDR:PORT`, a zenoh endpoint on this host.
    pub fn endpoint(&self, port: u16) -> String {
        format!("tcp/{}:{port}", self.addr)
    }

    /// A command that runs `program` inside the host (its network and mount namespaces).
    pub fn command(&self, program: impl AsRef<OsStr>) -> Command {
        let mut c = Command::new("nsenter");
        c.arg("--target").arg(self.holder_pid.to_string()).args(["--mount", "--net", "--"]).arg(program);
        c.stdin(Stdio::null());
        // SAFETY: prctl is async-signal-safe: a host's process dies with the test process.
        unsafe {
            c.pre_exec(|| {
                libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGKILL as libc::c_ulong, 0, 0, 0);
                Ok(())
            });
        }
        c
    }

    /// Starts `program ARGS…` in the host, stdout and stderr piped.
    pub fn spawn<S: AsRef<OsStr>>(&self, program: impl AsRef<OsStr>, args: &[S]) -> HostProcess {
        let mut c = self.command(program);
        c.args(args).stdout(Stdio::piped()).stderr(Stdio::piped());
        self.spawn_command(c)
    }

    /// Starts a command made by [`TestHost::command`].
    pub fn spawn_command(&self, mut c: Command) -> HostProcess {
        match c.spawn() {
            Ok(child) => HostProcess { pid: child.id() as i32, child: Some(child) },
            Err(e) => {
                panic!("unable to start a process in the test host {} ({}): {e}\n  ({NEEDS})", self.name, self.netns)
            }
        }
    }

    /// Starts `mlcd ARGS…` (this build's binary) in the host.
    pub fn spawn_mlcd(&self, args: &[&str]) -> HostProcess {
        self.spawn(crate::mlcd(), args)
    }

    /// Runs `program ARGS…` in the host to completion.
    pub fn run<S: AsRef<OsStr>>(&self, program: impl AsRef<OsStr>, args: &[S]) -> Output {
        let mut c = self.command(program);
        c.args(args);
        c.output()
            .unwrap_or_else(|e| panic!("unable to run a process in the test host {}: {e}\n  ({NEEDS})", self.name))
    }

    /// `path` (absolute) as this host sees it, from the root namespace:
    /// `/proc/HOLDER/root/PATH` (e.g. to read a file in its private `/dev/shm`).
    pub fn path(&self, path: impl AsRef<Path>) -> PathBuf {
        let p = path.as_ref();
        let rel = p.strip_prefix("/").unwrap_or(p);
        PathBuf::from(format!("/proc/{}/root", self.holder_pid)).join(rel)
    }

    /// The names in this host's private `/dev/shm`, sorted.
    pub fn shm_files(&self) -> Vec<String> {
        let dir = self.path("/dev/shm");
        let rd = std::fs::read_dir(&dir).unwrap_or_else(|e| panic!("{}: {e} (is the holder alive?)", dir.display()));
        let mut v: Vec<String> =
            rd.filter_map(|e| e.ok().map(|e| e.file_name().to_string_lossy().into_owned())).collect();
        v.sort();
        v
    }

    /// Every process in this host's network namespace except its holder, sorted: what must
    /// be empty after a run (no orphans).
    pub fn pids(&self) -> Vec<i32> {
        let mut v = Vec::new();
        let Ok(rd) = std::fs::read_dir("/proc") else { return v };
        for e in rd.flatten() {
            let Some(pid) = e.file_name().to_str().and_then(|s| s.parse::<i32>().ok()) else { continue };
            if pid == self.holder_pid {
                continue;
            }
            if std::fs::metadata(format!("/proc/{pid}/ns/net")).is_ok_and(|m| m.ino() == self.net_inode) {
                v.push(pid);
            }
        }
        v.sort();
        v
    }

    /// Cuts the host's link (`ip link set VETH down`): no packet passes until [`TestHost::link_up`].
    pub fn link_down(&self) {
        if let Err(e) = ip(&["link", "set", &self.veth, "down"]) {
            panic!("link down of {}: {e}\n  ({NEEDS})", self.name);
        }
    }
    /// Restores the host's link.
    pub fn link_up(&self) {
        if let Err(e) = ip(&["link", "set", &self.veth, "up"]) {
            panic!("link up of {}: {e}\n  ({NEEDS})", self.name);
        }
    }

    /// Puts `netem delay DELAY JITTER` on the host's outgoing link, when the kernel has the
    /// netem qdisc; `false` (nothing changed) when it has not — then use a
    /// [`crate::relay::Relay`].
    pub fn try_netem(&self, delay: Duration, jitter: Duration) -> bool {
        let (d, j) = (format!("{}us", delay.as_micros()), format!("{}us", jitter.as_micros()));
        ip(&["netns", "exec", &self.netns, "true"]).is_ok()
            && sh("tc", &["-n", &self.netns, "qdisc", "add", "dev", "eth0", "root", "netem", "delay", &d, &j]).is_ok()
    }

    /// SIGKILLs every process of the host (except the holder) until none is left, up to 5 s;
    /// the processes still there after that.
    pub fn kill_all(&self) -> Vec<i32> {
        let t0 = Instant::now();
        loop {
            let pids = self.pids();
            if pids.is_empty() || t0.elapsed() > Duration::from_secs(5) {
                return pids;
            }
            for &p in &pids {
                // SAFETY: SIGKILL to a process of this host's namespace (not reused: we just
                // listed it by its namespace).
                unsafe {
                    libc::kill(p, libc::SIGKILL);
                }
            }
            std::thread::sleep(Duration::from_millis(20));
        }
    }
}

/// Whether a network interface named `name` exists in the root namespace.
pub fn link_exists(name: &str) -> bool {
    Path::new("/sys/class/net").join(name).exists()
}

/// Whether the network namespace `name` exists.
pub fn netns_exists(name: &str) -> bool {
    Path::new("/run/netns").join(name).exists()
}

impl Drop for TestHost {
    fn drop(&mut self) {
        if self.net_inode != 0 {
            self.kill_all();
        }
        if let Some(mut h) = self.holder.take() {
            let _ = h.kill();
            let _ = h.wait();
        }
        let _ = ip(&["netns", "del", &self.netns]);
        let _ = ip(&["link", "del", &self.veth]);
        let t0 = Instant::now();
        while (link_exists(&self.veth) || netns_exists(&self.netns)) && t0.elapsed() < Duration::from_secs(5) {
            std::thread::sleep(Duration::from_millis(20));
        }
        let mut g = lock_bridge();
        if let Some(b) = g.as_mut() {
            b.users = b.users.saturating_sub(1);
            if b.users == 0 {
                let _ = ip(&["link", "del", &b.name]);
                *g = None;
            }
        }
    }
}

/// The text of a hosts file for `mlcd run --hosts FILE` (issue 15's format): `placement`
/// (e.g. `"auto"`) and one `[[hosts]]` table per `(name, endpoint)`, in order (the first host
/// runs the broker, planner and physics unless placed otherwise). Pass a relay's endpoint to
/// put a delay on the way to that host.
pub fn hosts_file(placement: &str, hosts: &[(&str, &str)]) -> String {
    let q = |s: &str| format!("\"{}\"", s.replace('\\', "\\\\").replace('"', "\\\""));
    let mut t = format!("placement = {}\n", q(placement));
    for (name, endpoint) in hosts {
        t.push_str(&format!("\n[[hosts]]\nname = {}\nendpoint = {}\n", q(name), q(endpoint)));
    }
    t
}

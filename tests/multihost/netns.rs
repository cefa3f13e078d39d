//! A lab of Linux network namespaces: several "hosts" wired to one switch, and the processes
//! that run on them.
//!
//! Each host is a namespace with loopback up and one veth interface `eth0` whose peer is a port
//! of the bridge `br0` in a switch namespace; every address sits in one private /24. Everything
//! is created inside the lab's own namespaces (the veth pairs are born there, never in the
//! namespace the test runs in), so no traffic leaves them and nothing outside changes.
//!
//! Names start with `vlamh<pid>-` so concurrent runs never collide. [`Lab`] owns every
//! namespace and every child process it started; dropping it (also while a test panics) kills
//! the children first, then deletes the namespaces, which destroys their interfaces with them.
//! On a panic it prints the tail of each child's log.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};

/// Mounts an empty /dev/shm, then runs its arguments.
const PRIVATE_SHM: &str = r#"mount -t tmpfs -o size=64m,mode=1777 vla-shm /dev/shm && exec "$@""#;

/// Whether this process may build namespaces: root, with iproute2's `ip` on the path.
pub fn can_build() -> Result<(), String> {
    let uid = std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("Uid:"))
                .and_then(|l| l.split_whitespace().nth(1).map(str::to_owned))
        })
        .unwrap_or_default();
    if uid != "0" {
        return Err(format!("not root (uid {uid:?})"));
    }
    match Command::new("ip").arg("-V").output() {
        Ok(out) if out.status.success() => Ok(()),
        Ok(out) => Err(format!("`ip -V` failed: {}", out.status)),
        Err(e) => Err(format!("`ip` (iproute2) is missing: {e}")),
    }
}

/// Runs `ip ARGS`, panicking with its stderr when it fails.
pub fn ip(args: &[&str]) {
    let out = Command::new("ip")
        .args(args)
        .output()
        .unwrap_or_else(|e| panic!("running ip {args:?}: {e}"));
    assert!(
        out.status.success(),
        "ip {args:?} failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
}

/// One host of the lab.
#[derive(Clone, Debug)]
pub struct Host {
    /// Short name ("hub").
    pub name: String,
    /// The namespace's name.
    pub netns: String,
    /// Its address on the lab network.
    pub addr: String,
    /// Its port on the switch.
    pub port: String,
}

/// A child process running inside a host.
pub struct Proc {
    /// Short name, for messages and its log file.
    pub name: String,
    /// The host's namespace.
    pub netns: String,
    /// The process (`ip netns exec` execs the program, so this is the program's pid).
    pub child: Child,
    /// Where stdout and stderr go (stdout may instead be piped).
    pub log: PathBuf,
}

impl Proc {
    /// Still running?
    pub fn alive(&mut self) -> bool {
        matches!(self.child.try_wait(), Ok(None))
    }
}

/// The namespaces, links and processes of one test.
pub struct Lab {
    prefix: String,
    switch: Option<String>,
    hosts: Vec<Host>,
    /// Every process started in the lab, in start order.
    pub procs: Vec<Proc>,
    logs: PathBuf,
}

impl Lab {
    /// Builds a switch and one host per name, with addresses `<net>.1`, `<net>.2`, ... in
    /// `<net>.0/24` (`net` is three octets, e.g. "10.213.0"); logs go to `logs`.
    pub fn new(net: &str, names: &[&str], logs: &Path) -> Lab {
        let mut lab = Lab {
            prefix: format!("vlamh{}-", std::process::id()),
            switch: None,
            hosts: Vec::new(),
            procs: Vec::new(),
            logs: logs.to_owned(),
        };
        // The lab owns each namespace from the moment it exists, so a failure half-way still
        // deletes what was made.
        let switch = format!("{}sw", lab.prefix);
        ip(&["netns", "add", &switch]);
        lab.switch = Some(switch.clone());
        ip(&["-n", &switch, "link", "set", "lo", "up"]);
        ip(&["-n", &switch, "link", "add", "br0", "type", "bridge"]);
        ip(&["-n", &switch, "link", "set", "br0", "up"]);
        for (i, name) in names.iter().enumerate() {
            let netns = format!("{}{name}", lab.prefix);
            ip(&["netns", "add", &netns]);
            let host = Host {
                name: (*name).to_owned(),
                netns: netns.clone(),
                addr: format!("{net}.{}", i + 1),
                port: format!("p-{name}"),
            };
            lab.hosts.push(host.clone());
            ip(&["-n", &netns, "link", "set", "lo", "up"]);
            ip(&[
                "-n", &netns, "link", "add", "eth0", "type", "veth", "peer", "name", &host.port,
                "netns", &switch,
            ]);
            ip(&[
                "-n",
                &netns,
                "addr",
                "add",
                &format!("{}/24", host.addr),
                "dev",
                "eth0",
            ]);
            ip(&["-n", &netns, "link", "set", "eth0", "up"]);
            ip(&["-n", &switch, "link", "set", &host.port, "master", "br0"]);
            ip(&["-n", &switch, "link", "set", &host.port, "up"]);
        }
        lab
    }

    /// The host named `name`.
    pub fn host(&self, name: &str) -> &Host {
        self.hosts
            .iter()
            .find(|h| h.name == name)
            .unwrap_or_else(|| panic!("no host {name} in the lab"))
    }

    /// Pulls (`up = false`) or plugs back (`up = true`) the cable of host `name` at the switch:
    /// the host keeps its address and its processes, and nobody gets a reset, as with a dead
    /// link in the field.
    pub fn set_link(&self, name: &str, up: bool) {
        let switch = self.switch.clone().unwrap_or_default();
        let port = self.host(name).port.clone();
        ip(&[
            "-n",
            &switch,
            "link",
            "set",
            &port,
            if up { "up" } else { "down" },
        ]);
    }

    /// Starts `program ARGS` inside host `host` with `env`; stdout is piped when `pipe_stdout`
    /// (the caller reads it), otherwise it goes to the log with stderr. Returns its index.
    pub fn spawn(
        &mut self,
        host: &str,
        name: &str,
        program: &Path,
        args: &[String],
        env: &[(&str, String)],
        pipe_stdout: bool,
    ) -> usize {
        let netns = self.host(host).netns.clone();
        let log = self.logs.join(format!("{name}.log"));
        let file = std::fs::File::create(&log).expect("log file");
        let stdout = if pipe_stdout {
            Stdio::piped()
        } else {
            Stdio::from(file.try_clone().expect("log file"))
        };
        let mut command = Command::new("ip");
        command
            .args(["netns", "exec", &netns])
            // `ip netns exec` gives the process a mount namespace of its own; a fresh /dev/shm
            // in it keeps zenoh's shared memory, which needs one /dev/shm on both sides, from
            // carrying messages between hosts, as it cannot between machines (nor, here,
            // between two processes of one host).
            .args(["sh", "-c", PRIVATE_SHM, "sh"])
            .arg(program)
            .args(args)
            .env("RUST_LOG", "info,zenoh=warn")
            .stdin(if pipe_stdout {
                Stdio::piped()
            } else {
                Stdio::null()
            })
            .stdout(stdout)
            .stderr(file);
        for (key, value) in env {
            command.env(key, value);
        }
        let child = command
            .spawn()
            .unwrap_or_else(|e| panic!("starting {name} in {netns}: {e}"));
        self.procs.push(Proc {
            name: name.to_owned(),
            netns,
            child,
            log,
        });
        self.procs.len() - 1
    }

    /// The process named `name`.
    pub fn proc(&mut self, name: &str) -> &mut Proc {
        self.procs
            .iter_mut()
            .find(|p| p.name == name)
            .unwrap_or_else(|| panic!("no process {name}"))
    }

    /// The pids the kernel lists inside host `host`'s namespace.
    pub fn pids_in(&self, host: &str) -> Vec<u32> {
        let netns = &self.host(host).netns;
        let out = Command::new("ip")
            .args(["netns", "pids", netns])
            .output()
            .unwrap_or_else(|e| panic!("ip netns pids {netns}: {e}"));
        String::from_utf8_lossy(&out.stdout)
            .split_whitespace()
            .filter_map(|p| p.parse().ok())
            .collect()
    }

    /// The last `lines` lines of every child's log.
    pub fn log_tails(&self, lines: usize) -> String {
        let mut text = String::new();
        for p in &self.procs {
            let log = std::fs::read_to_string(&p.log).unwrap_or_default();
            let all: Vec<&str> = log.lines().collect();
            let from = all.len().saturating_sub(lines);
            text.push_str(&format!("---- {} ({}) ----\n", p.name, p.netns));
            for line in &all[from..] {
                text.push_str(line);
                text.push('\n');
            }
        }
        text
    }
}

impl Drop for Lab {
    fn drop(&mut self) {
        if std::thread::panicking() {
            eprintln!("{}", self.log_tails(40));
        }
        for p in &mut self.procs {
            let _ = p.child.kill();
            let _ = p.child.wait();
        }
        // Deleting a namespace destroys its interfaces; a veth pair dies with either end.
        let names = self
            .hosts
            .iter()
            .map(|h| h.netns.clone())
            .chain(self.switch.clone());
        for netns in names {
            let _ = Command::new("ip")
                .args(["netns", "del", &netns])
                .stderr(Stdio::null())
                .status();
        }
    }
}

//! Hosts for multi-host tests on one machine: Linux network namespaces the
//! test creates, one LAN between them (a bridge inside the first namespace,
//! a veth pair per host), private addresses, all deleted on drop.

use std::process::Command;

/// Why the namespaces could not be made (the test then says so and skips).
#[derive(Debug)]
pub struct Unavailable(pub String);

/// A LAN of namespaces `10.{subnet}.0.{1..}`: host 0 holds the bridge.
pub struct Lan {
    pub names: Vec<String>,
    subnet: u8,
}

fn ip(args: &[&str]) -> Result<(), Unavailable> {
    let out = Command::new("ip")
        .args(args)
        .output()
        .map_err(|e| Unavailable(format!("running ip: {e}")))?;
    if out.status.success() {
        Ok(())
    } else {
        Err(Unavailable(format!(
            "ip {}: {}",
            args.join(" "),
            String::from_utf8_lossy(&out.stderr).trim()
        )))
    }
}

impl Lan {
    /// One namespace per host name (prefixed with a per-process tag).
    pub fn new(hosts: &[&str]) -> Result<Lan, Unavailable> {
        let pid = std::process::id();
        let subnet = 100 + (pid % 100) as u8;
        let lan = Lan {
            names: hosts.iter().map(|h| format!("tt{pid}-{h}")).collect(),
            subnet,
        };
        for n in &lan.names {
            ip(&["netns", "add", n])?;
        }
        let hub = lan.names[0].clone();
        let x = |ns: &str, args: &[&str]| {
            let mut a = vec!["netns", "exec", ns, "ip"];
            a.extend_from_slice(args);
            ip(&a)
        };
        x(&hub, &["link", "add", "br0", "type", "bridge"])?;
        x(
            &hub,
            &[
                "addr",
                "add",
                &format!("{}/24", lan.address(0)),
                "dev",
                "br0",
            ],
        )?;
        x(&hub, &["link", "set", "br0", "up"])?;
        for (i, n) in lan.names.iter().enumerate() {
            x(n, &["link", "set", "lo", "up"])?;
            if i == 0 {
                continue;
            }
            let port = format!("p{i}");
            x(
                &hub,
                &[
                    "link", "add", &port, "type", "veth", "peer", "name", "eth0", "netns", n,
                ],
            )?;
            x(&hub, &["link", "set", &port, "master", "br0", "up"])?;
            x(
                n,
                &[
                    "addr",
                    "add",
                    &format!("{}/24", lan.address(i)),
                    "dev",
                    "eth0",
                ],
            )?;
            x(n, &["link", "set", "eth0", "up"])?;
        }
        Ok(lan)
    }

    /// Host `i`'s address on the LAN.
    pub fn address(&self, i: usize) -> String {
        format!("10.{}.0.{}", self.subnet, i + 1)
    }

    /// `ip netns exec <host i> program`.
    pub fn command(&self, i: usize, program: &std::path::Path) -> Command {
        let mut c = Command::new("ip");
        c.args(["netns", "exec", &self.names[i]]).arg(program);
        c
    }

    /// Runs `f` on a thread inside host `i`'s namespace (its sockets are
    /// that host's: loopback there, the LAN from there).
    pub fn run_in<T: Send + 'static>(&self, i: usize, f: impl FnOnce() -> T + Send + 'static) -> T {
        let path = format!("/var/run/netns/{}", self.names[i]);
        std::thread::spawn(move || {
            use std::os::fd::AsRawFd;
            let ns = std::fs::File::open(&path).expect("the namespace file");
            // SAFETY: setns on an open namespace file descriptor affects only
            // this thread, which exists to run `f` there.
            let rc = unsafe { libc::setns(ns.as_raw_fd(), libc::CLONE_NEWNET) };
            assert_eq!(rc, 0, "setns {path}: {}", std::io::Error::last_os_error());
            f()
        })
        .join()
        .expect("the thread in the namespace")
    }
}

impl Drop for Lan {
    fn drop(&mut self) {
        for n in &self.names {
            // Kill whatever is left inside, then the namespace.
            let _ = Command::new("ip")
                .args(["netns", "pids", n])
                .output()
                .map(|o| {
                    for pid in String::from_utf8_lossy(&o.stdout).split_whitespace() {
                        let _ = Command::new("kill").args(["-9", pid]).status();
                    }
                });
            let _ = ip(&["netns", "del", n]);
        }
    }
}

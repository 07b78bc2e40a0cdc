//! End-to-end tests of the real binary: `matchingd run` with all its role processes on the
//! simulator, driven through the Rust client.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::{
    path::{Path, PathBuf},
    time::{Duration, Instant},
};

use matching_client::{
    Client, monotonic_nanos,
    services::{Services, ipc},
};
use matching_ipc_schema::{
    CloudPoint, MessageHeader, NO_ANCHOR, SceneFrameHeader, hold, role, services as names,
};
use matchingd::{
    config::{Config, Execute, Matching, PolicyKind, Role},
    demo_cmd::{Daemon, run_episode, toml_of, wait_for_roles},
    demo_store::{demo_path, read_demo},
};

const ROLES: [u32; 4] = [role::SIM, role::MATCHER, role::POLICY, role::PLANNER];

struct Setup {
    _dir: tempfile::TempDir,
    data_dir: PathBuf,
    config: Config,
    daemon: Daemon,
    client: Client,
}

/// The expert's demo of `config`'s scenario, as `matchingd demo` records it (every third step).
fn expert_demo(config: &Config) -> Vec<matching_client::DemoFrame> {
    matchingd::scene::record_demo(
        &matching_sim::scenario::Scenario::new(&config.sim.scenario).unwrap(),
        &matching_sim::scenario::renderer(&config.sim.scenario).unwrap(),
        3,
        config.sim.scenario.labels,
    )
    .unwrap()
}

fn start(name: &str) -> Setup {
    start_with(name, |_, _| {})
}

/// Starts a daemon on the default config as `adjust` (given the test's directory) leaves it.
fn start_with(name: &str, adjust: impl FnOnce(&mut Config, &Path)) -> Setup {
    launch(name, false, adjust)
}

/// [`start_with`], recording to `episode.mcap` in the test's directory (beside `data`).
fn start_recorded(name: &str, adjust: impl FnOnce(&mut Config, &Path)) -> Setup {
    launch(name, true, adjust)
}

fn launch(name: &str, record: bool, adjust: impl FnOnce(&mut Config, &Path)) -> Setup {
    let dir = tempfile::tempdir().unwrap();
    let mut config = Config {
        instance: format!("test-{name}-{}", std::process::id()),
        data_dir: dir.path().join("data"),
        ..Config::default()
    };
    // The tests below are about the daemon, not the policy's skill: they run the retargeting
    // baseline (deterministic, and fast in a debug build) unless they choose the learned one.
    config.policy.kind = PolicyKind::Retarget;
    adjust(&mut config, dir.path());
    // Several daemons share 2 cores while the tests run in parallel: a command's life is long
    // enough for that load, so a late command would mean a real fault, not a busy machine.
    config.planner.command_deadline_ms = 500;
    let path = dir.path().join("matchingd.toml");
    std::fs::write(&path, toml_of(&config).unwrap()).unwrap();
    let record = record.then(|| dir.path().join("episode.mcap"));
    let daemon = Daemon::start(matchingd_e2e::matchingd(), &path, record.as_deref()).unwrap();
    let client = Client::connect(&config.instance)
        .unwrap()
        .with_timeout(Duration::from_secs(30));
    let roles: Vec<u32> = ROLES
        .into_iter()
        .zip([Role::Sim, Role::Matcher, Role::Policy, Role::Planner])
        .filter(|(_, r)| config.supervisor.roles.contains(r))
        .map(|(code, _)| code)
        .collect();
    wait_for_roles(&client, &roles, Duration::from_secs(90)).unwrap();
    Setup {
        data_dir: config.data_dir.clone(),
        _dir: dir,
        config,
        daemon,
        client,
    }
}

#[test]
fn a_demo_is_persisted_before_its_ack_and_the_baseline_succeeds_in_a_new_layout() {
    // The recording goes on in parts of 4 s: the episode spans several.
    let mut s = start_recorded("episode", |c, _| c.recording.split_seconds = 4);
    assert!(s.daemon.pid() > 0);
    // run_episode records the expert demo in the reference layout, pushes it through the client,
    // starts the episode in the Layout-Easy layout and waits for the simulator's success predicate.
    let outcome = run_episode(&mut s.client, &s.config, 7, Duration::from_secs(120)).unwrap();
    // The demo was acknowledged as persisted, so its file is complete on disk.
    let frames = read_demo(&demo_path(&s.data_dir.join("demos"), 7)).unwrap();
    assert!(frames.len() > 10);
    assert!(
        outcome.success,
        "the task did not succeed within {:.0} s",
        outcome.seconds
    );
    // The episode stopped, the simulator put its world back for the next one: the task is
    // undone again (its success flag cleared).
    let sim = beats_of(&s.client, role::SIM, Duration::from_secs(1));
    assert_eq!(
        sim.last().map(|b| b.flag),
        Some(0),
        "the world was not reset"
    );
    // Once the daemon has stopped, every channel of the recording decodes with its schema, log
    // times are wall-clock and monotone per channel, and the metadata holds the config: in
    // every part, each a complete MCAP file with the camera transforms of its own; the episode's
    // outcome is in exactly one part.
    let recording = s.data_dir.parent().unwrap().join("episode.mcap");
    drop(s.daemon);
    let parts: Vec<PathBuf> = (0..)
        .map(|part| matchingd::recorder::part_path(&recording, part))
        .take_while(|path| path.exists())
        .collect();
    assert!(parts.len() >= 2, "one part only: {parts:?}");
    let mut topics = std::collections::BTreeSet::new();
    let mut outcomes = Vec::new();
    for part in &parts {
        let (part_topics, part_outcomes) =
            check_recording(&std::fs::read(part).unwrap(), &s.config);
        topics.extend(part_topics);
        outcomes.extend(part_outcomes);
    }
    for expected in [
        "/camera_0/points",
        "/camera_0/image",
        "/camera_0/calibration",
        "/tf",
        "/ground_truth/anchors",
        "/arm_command/target",
        "/arm_command",
        "/robot_state",
        "/keypoint_graph/nodes",
        "/action_chunk/poses",
        "/scene_frame",
        "/episode",
    ] {
        assert!(
            topics.contains(expected),
            "{expected} missing from {topics:?}"
        );
    }
    assert_eq!(outcomes.len(), 1, "outcome records: {outcomes:?}");
    let outcome = &outcomes[0];
    assert_eq!(outcome["class"], "success", "{outcome}");
}

/// Checks one part of a `run --record` file (see the caller); returns its topics and the
/// episode outcomes in its metadata.
fn check_recording(
    bytes: &[u8],
    config: &Config,
) -> (std::collections::BTreeSet<String>, Vec<serde_json::Value>) {
    use foxglove::{
        Decode,
        messages::{CameraCalibration, FrameTransforms, PointCloud, PosesInFrame, RawImage},
    };
    let started_after = 1_700_000_000_000_000_000u64; // 2023-11: a wall-clock time, not uptime
    let mut last_log = std::collections::BTreeMap::<String, u64>::new();
    let mut cameras_placed = false;
    for message in mcap::MessageStream::new(bytes).unwrap() {
        let message = message.unwrap();
        let topic = message.channel.topic.clone();
        let schema = message.channel.schema.as_ref().map(|s| s.name.clone());
        let data = &message.data[..];
        let decoded = match schema.as_deref().unwrap_or("") {
            "foxglove.PointCloud" => PointCloud::decode(data).is_ok(),
            "foxglove.RawImage" => RawImage::decode(data).is_ok(),
            "foxglove.CameraCalibration" => CameraCalibration::decode(data).is_ok(),
            "foxglove.FrameTransforms" => FrameTransforms::decode(data).is_ok(),
            "foxglove.PosesInFrame" => PosesInFrame::decode(data).is_ok(),
            _ => {
                message.channel.message_encoding == "json"
                    && serde_json::from_slice::<serde_json::Value>(data).is_ok()
            }
        };
        assert!(decoded, "{topic} ({schema:?}) does not decode");
        if topic == "/tf" {
            let transforms = FrameTransforms::decode(data).unwrap().transforms;
            cameras_placed |= transforms.iter().any(|t| t.child_frame_id == "camera_0");
        }
        assert!(
            message.log_time > started_after,
            "{topic}: log time {}",
            message.log_time
        );
        let last = last_log.entry(topic.clone()).or_insert(0);
        assert!(
            message.log_time >= *last,
            "{topic}: log time went backwards"
        );
        *last = message.log_time;
    }
    assert!(cameras_placed, "a part without camera_0's transform");
    let summary = mcap::Summary::read(bytes).unwrap().unwrap();
    let index = summary
        .metadata_indexes
        .iter()
        .find(|m| m.name == "matchingd")
        .expect("the matchingd metadata record");
    let record = mcap::read::metadata(bytes, index).unwrap();
    assert_eq!(
        Config::parse(&record.metadata["config"]).unwrap(),
        *config,
        "the recorded config"
    );
    // The episode's outcome as the simulator traced it.
    let outcomes = summary
        .metadata_indexes
        .iter()
        .filter(|m| m.name == "episode-7")
        .map(|index| {
            let record = mcap::read::metadata(bytes, index).unwrap();
            assert_eq!(record.metadata["class"], "success", "{:?}", record.metadata);
            serde_json::from_str(&record.metadata["outcome"]).unwrap()
        })
        .collect();
    (last_log.into_keys().collect(), outcomes)
}

#[test]
fn with_rgbd_matching_alone_the_baseline_succeeds_in_a_new_layout() {
    // No ground-truth correspondences: the matcher segments, describes, matches and tracks.
    // The episode's first matching takes longer than a heartbeat timeout this short (about
    // 0.4 s in a debug build): the matcher keeps beating while it runs, so it is not restarted.
    let mut s = start_with("rgbd", |config, _| {
        config.matcher.matching = Matching::TwoStage;
        config.supervisor.heartbeat_timeout_ms = 300;
    });
    let outcome = run_episode(&mut s.client, &s.config, 3, Duration::from_secs(120)).unwrap();
    assert!(
        outcome.success,
        "the task did not succeed within {:.0} s on two-stage matching",
        outcome.seconds
    );
    let matcher = beats_of(&s.client, role::MATCHER, Duration::from_millis(300));
    assert_eq!(
        matcher.last().map(|b| b.restarts),
        Some(0),
        "the matcher was restarted while it matched"
    );
}

/// Whether process `pid` has ended (gone, or a zombie nobody reaped yet).
fn ended(pid: u32) -> bool {
    !matchingd::status_cmd::running(pid)
}

#[test]
fn roles_stop_when_the_supervisor_is_killed_without_stopping_them() {
    let s = start("orphans");
    let pids: std::collections::BTreeSet<u32> = ROLES
        .iter()
        .flat_map(|r| beats_of(&s.client, *r, Duration::from_millis(300)))
        .map(|b| b.pid)
        .collect();
    assert_eq!(pids.len(), ROLES.len(), "{pids:?}");
    let supervisor = rustix::process::Pid::from_raw(s.daemon.pid() as i32).unwrap();
    rustix::process::kill_process(supervisor, rustix::process::Signal::KILL).unwrap();
    let until = Instant::now() + Duration::from_secs(5);
    while Instant::now() < until && !pids.iter().all(|p| ended(*p)) {
        std::thread::sleep(Duration::from_millis(50));
    }
    let left: Vec<u32> = pids.iter().copied().filter(|p| !ended(*p)).collect();
    assert!(left.is_empty(), "roles {left:?} outlived their supervisor");
}

#[test]
fn roles_stopped_and_continued_go_on_without_a_restart() {
    // A job-control stop, a debugger or a profiler attaching: each role stopped for less than
    // the heartbeat timeout and continued. Its interrupted wait (EINTR) is no request to stop.
    let s = start("stopcont");
    let pid_of = |role: u32| {
        beats_of(&s.client, role, Duration::from_millis(300))
            .last()
            .map(|b| b.pid)
    };
    let before: Vec<Option<u32>> = ROLES.iter().map(|r| pid_of(*r)).collect();
    for pid in before.iter().flatten() {
        let pid = rustix::process::Pid::from_raw(*pid as i32).unwrap();
        rustix::process::kill_process(pid, rustix::process::Signal::STOP).unwrap();
        std::thread::sleep(Duration::from_millis(300));
        rustix::process::kill_process(pid, rustix::process::Signal::CONT).unwrap();
    }
    std::thread::sleep(Duration::from_millis(1500));
    let after: Vec<Option<u32>> = ROLES.iter().map(|r| pid_of(*r)).collect();
    assert!(before.iter().all(Option::is_some), "{before:?}");
    assert_eq!(before, after, "a role stopped and continued was replaced");
}

#[test]
fn a_client_of_another_user_is_told_why_and_is_served_as_the_daemons_user() {
    // Two users: the daemon runs as this test's (root), a client as `nobody` (runuser clears
    // its groups). iceoryx2 0.10 makes every service owner-only, so the other user's client
    // must be refused with the reason and the way out, and the same client run as the
    // daemon's user is served (deploy/README.md, "Clients of another user").
    let runuser = Path::new("/usr/sbin/runuser");
    if !rustix::process::geteuid().is_root() || !runuser.exists() {
        eprintln!("skipped: running a client as another user needs root and runuser");
        return;
    }
    let s = start("twousers");
    // The binary and the config where `nobody` can read them.
    let shared = tempfile::tempdir().unwrap();
    let readable = |path: &Path, mode: u32| {
        use std::os::unix::fs::PermissionsExt;
        std::fs::set_permissions(path, std::fs::Permissions::from_mode(mode)).unwrap();
    };
    readable(shared.path(), 0o755);
    let bin = shared.path().join("matchingd");
    std::fs::copy(matchingd_e2e::matchingd(), &bin).unwrap();
    readable(&bin, 0o755);
    let config = shared.path().join("matchingd.toml");
    std::fs::write(&config, toml_of(&s.config).unwrap()).unwrap();
    readable(&config, 0o644);
    let status = |user: &str| {
        std::process::Command::new(runuser)
            .args(["-u", user, "--"])
            .arg(&bin)
            .arg("status")
            .arg("--config")
            .arg(&config)
            .env("NO_COLOR", "1")
            .output()
            .unwrap()
    };
    let other = status("nobody");
    let said = String::from_utf8_lossy(&other.stderr);
    assert!(!other.status.success(), "served another user: {said}");
    assert!(
        said.contains("belongs to uid 0") && said.contains("Clients of another user"),
        "{said}"
    );
    let own = status("root");
    let table = String::from_utf8_lossy(&own.stdout);
    assert!(
        own.status.success() && table.contains("matcher"),
        "{table}{}",
        String::from_utf8_lossy(&own.stderr)
    );
}

fn beats_of(client: &Client, role: u32, wait: Duration) -> Vec<matching_ipc_schema::Heartbeat> {
    let started = Instant::now();
    let mut beats = Vec::new();
    while started.elapsed() < wait {
        beats.extend(
            client
                .status()
                .unwrap()
                .into_iter()
                .filter(|b| b.role == role),
        );
        std::thread::sleep(Duration::from_millis(20));
    }
    beats
}

#[test]
fn a_killed_policy_is_restarted_and_no_command_outlives_its_deadline() {
    // A slow restart, so the plan runs out while the policy is down.
    let mut s = start_with("kill", |config, _| {
        config.supervisor.restart_backoff_ms = 2000;
    });
    let scene_demo = expert_demo(&s.config);
    s.client.push_demo(1, &scene_demo).unwrap();
    s.client.start_episode(1, &[1]).unwrap();
    let commands = s.client.arm_commands().unwrap();
    std::thread::sleep(Duration::from_millis(1500));
    let policy_pid = beats_of(&s.client, role::POLICY, Duration::from_millis(300))
        .last()
        .unwrap()
        .pid;
    // Only what the planner sends from the kill on counts below.
    while commands.receive().unwrap().is_some() {}
    rustix::process::kill_process(
        rustix::process::Pid::from_raw(policy_pid as i32).unwrap(),
        rustix::process::Signal::KILL,
    )
    .unwrap();
    // Every command the planner sends while the policy is down, and after, carries a deadline in
    // the future when it is sent; the simulator counts (as dropped) any it receives too late.
    // While it is down the arm holds still, each command saying why: no chunk arrives, so none
    // is executed.
    let started = Instant::now();
    let mut restarted = None;
    let mut held: Vec<[f32; 7]> = Vec::new();
    let mut upstream_down = 0;
    while started.elapsed() < Duration::from_secs(20) && restarted.is_none() {
        restarted = client_policy_pid(&s.client).filter(|pid| *pid != policy_pid);
        while let Some(c) = commands.receive().unwrap() {
            let c = c.payload();
            assert!(c.deadline_nanos > c.header.capture_stamp_nanos);
            if restarted.is_none() && matches!(c.hold, hold::NO_CHUNK | hold::UPSTREAM_DOWN) {
                held.push(c.world_from_gripper);
                upstream_down += usize::from(c.hold == hold::UPSTREAM_DOWN);
            }
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    assert!(
        restarted.is_some(),
        "the supervisor did not restart the policy"
    );
    // Down for the 2 s of backoff and its start: the planner says so (after 1 s of silence).
    assert!(
        upstream_down > 20,
        "only {upstream_down} of {} held commands say the policy is down",
        held.len()
    );
    assert!(
        held.len() > 50,
        "only {} commands held while the policy was down",
        held.len()
    );
    // At rest on the plan's last waypoint (within the follower's settling tolerance).
    let rest = matching_geometry::pose::pose_from_array(&held[held.len() - 1]).translation;
    let spread = held
        .iter()
        .map(|p| (matching_geometry::pose::pose_from_array(p).translation - rest).length())
        .fold(0.0f32, f32::max);
    assert!(
        spread < 2e-3,
        "the arm moved {spread} m while holding for a chunk"
    );
    assert!(held[held.len() - 20..].windows(2).all(|w| w[0] == w[1]));
    // The restarted policy joins the running episode and answers chunk requests again.
    let chunks = s.client.action_chunks().unwrap();
    let started = Instant::now();
    let mut answered = false;
    while started.elapsed() < Duration::from_secs(20) && !answered {
        answered = chunks
            .receive()
            .unwrap()
            .is_some_and(|c| c.payload().episode_id == 1);
        std::thread::sleep(Duration::from_millis(20));
    }
    assert!(answered, "no chunk after the policy's restart");
    let sim = beats_of(&s.client, role::SIM, Duration::from_secs(2));
    let last = sim.last().unwrap();
    assert_eq!(
        last.dropped, 0,
        "the simulator received {} commands past their deadline",
        last.dropped
    );
    assert!(last.processed > 0);
    s.client.stop_episode(1).unwrap();
}

/// The pid of `role`'s process once one other than `old` beats in episode `episode_id`.
/// The pid of `role`'s successor of process `old` once it beats in episode `episode_id`; an error
/// when it beats in another episode first (while it loads, a role rejoining the running episode
/// says so: "no episode" would tell a client the episode had ended) or never rejoins.
fn rejoined(
    client: &Client,
    role: u32,
    old: u32,
    episode_id: u64,
    wait: Duration,
) -> Result<u32, String> {
    let started = Instant::now();
    while started.elapsed() < wait {
        let beat = client
            .status()
            .unwrap()
            .into_iter()
            .find(|b| b.role == role && b.pid != old);
        match beat {
            Some(b) if b.episode_id == episode_id => return Ok(b.pid),
            Some(b) => return Err(format!("it beat in episode {} first", b.episode_id)),
            None => std::thread::sleep(Duration::from_millis(5)),
        }
    }
    Err("it never beat again".into())
}

#[test]
fn a_killed_matcher_or_planner_rejoins_the_running_episode_and_the_task_succeeds() {
    let mut s = start("rejoin");
    let scene_demo = expert_demo(&s.config);
    s.client.push_demo(4, &scene_demo).unwrap();
    s.client.start_episode(4, &[4]).unwrap();
    let started = Instant::now();
    for (role, name) in [(role::MATCHER, "matcher"), (role::PLANNER, "planner")] {
        std::thread::sleep(Duration::from_millis(1500));
        let pid = beats_of(&s.client, role, Duration::from_millis(300))
            .last()
            .unwrap()
            .pid;
        rustix::process::kill_process(
            rustix::process::Pid::from_raw(pid as i32).unwrap(),
            rustix::process::Signal::KILL,
        )
        .unwrap();
        if let Err(e) = rejoined(&s.client, role, pid, 4, Duration::from_secs(20)) {
            panic!("the restarted {name} did not rejoin episode 4: {e}");
        }
    }
    let mut success = false;
    while started.elapsed() < Duration::from_secs(90) && !success {
        success = s
            .client
            .status()
            .unwrap()
            .iter()
            .any(|b| b.role == role::SIM && b.flag == 1 && b.episode_id == 4);
        std::thread::sleep(Duration::from_millis(50));
    }
    assert!(
        success,
        "the episode did not succeed after its matcher and planner were killed"
    );
    s.client.stop_episode(4).unwrap();
    // Stopped: no episode for a role restarted from now on to rejoin.
    assert_eq!(matchingd::episode_store::load(&s.data_dir), None);
}

/// A tmpfs mounted at a folder (root only), unmounted when dropped.
struct Tmpfs(PathBuf);

impl Tmpfs {
    fn mount(dir: &Path, size: &str) -> Self {
        std::fs::create_dir_all(dir).unwrap();
        let mounted = std::process::Command::new("mount")
            .args(["-t", "tmpfs", "-o", &format!("size={size}"), "tmpfs"])
            .arg(dir)
            .status()
            .unwrap();
        assert!(mounted.success(), "mount -t tmpfs {}", dir.display());
        Self(dir.to_owned())
    }

    /// Bytes free on it.
    fn free(&self) -> u64 {
        let stat = rustix::fs::statvfs(&self.0).unwrap();
        stat.f_bavail * stat.f_frsize
    }
}

impl Drop for Tmpfs {
    fn drop(&mut self) {
        let _ = std::process::Command::new("umount")
            .arg("-l")
            .arg(&self.0)
            .status();
    }
}

#[test]
fn a_full_disk_refuses_the_upload_and_damages_no_acknowledged_demo() {
    if !rustix::process::geteuid().is_root() {
        eprintln!("skipped: mounting the small data dir (a tmpfs) needs root");
        return;
    }
    // A data dir of 32 MB: room for one demo (about 11 MB), then filled up.
    let mut tmpfs = None;
    let mut s = start_with("disk-full", |config, _| {
        tmpfs = Some(Tmpfs::mount(&config.data_dir, "32m"));
    });
    let tmpfs = tmpfs.unwrap();
    let demo = expert_demo(&s.config);
    s.client.push_demo(1, &demo).unwrap();
    let filler = s.data_dir.join("filler");
    let leave = 256 * 1024;
    std::fs::write(&filler, vec![0u8; (tmpfs.free() - leave) as usize]).unwrap();

    let refused = s.client.push_demo(2, &demo).unwrap_err();
    assert!(
        matches!(
            refused,
            matching_client::ClientError::Refused {
                status: matching_ipc_schema::status::STORAGE_FAILED,
                ..
            }
        ),
        "{refused}"
    );
    assert!(
        refused.to_string().contains("could not be stored"),
        "{refused}"
    );
    // The acknowledged demo reads back whole, nothing of the refused one is left, the matcher
    // was not restarted and an episode still starts on the stored demo.
    let demos = s.data_dir.join("demos");
    assert_eq!(read_demo(&demo_path(&demos, 1)).unwrap().len(), demo.len());
    let left: Vec<_> = std::fs::read_dir(&demos)
        .unwrap()
        .map(|e| e.unwrap().file_name())
        .collect();
    assert_eq!(
        left,
        [demo_path(&demos, 1).file_name().unwrap()],
        "{left:?}"
    );
    let matcher = beats_of(&s.client, role::MATCHER, Duration::from_millis(300));
    assert_eq!(matcher.last().map(|b| b.restarts), Some(0));
    s.client.start_episode(1, &[1]).unwrap();
    s.client.stop_episode(1).unwrap();
    // Room again: the same upload goes through.
    std::fs::remove_file(&filler).unwrap();
    s.client.push_demo(2, &demo).unwrap();
    assert_eq!(read_demo(&demo_path(&demos, 2)).unwrap().len(), demo.len());
    drop(s);
    drop(tmpfs);
}

#[test]
fn a_killed_simulator_ends_its_episode_instead_of_leaving_it_hanging() {
    let mut s = start("simkill");
    let scene_demo = expert_demo(&s.config);
    s.client.push_demo(6, &scene_demo).unwrap();
    s.client.start_episode(6, &[6]).unwrap();
    std::thread::sleep(Duration::from_millis(1500));
    let sim = beats_of(&s.client, role::SIM, Duration::from_millis(300))
        .last()
        .unwrap()
        .pid;
    rustix::process::kill_process(
        rustix::process::Pid::from_raw(sim as i32).unwrap(),
        rustix::process::Signal::KILL,
    )
    .unwrap();
    // The restarted simulator's world is reset: it stops the episode, and every role leaves it.
    assert!(
        rejoined(&s.client, role::SIM, sim, 0, Duration::from_secs(20)).is_ok(),
        "no restarted simulator"
    );
    let started = Instant::now();
    let mut left = false;
    while started.elapsed() < Duration::from_secs(20) && !left {
        let beats = s.client.status().unwrap();
        left = [role::MATCHER, role::PLANNER, role::POLICY]
            .iter()
            .all(|r| beats.iter().any(|b| b.role == *r && b.episode_id == 0));
        std::thread::sleep(Duration::from_millis(50));
    }
    assert!(left, "the interrupted episode was not ended");
    assert_eq!(matchingd::episode_store::load(&s.data_dir), None);
}

#[test]
fn rejected_chunks_and_robot_states_never_move_the_arm() {
    use matching_ipc_schema::{
        Action, ActionChunk, ArmCommand, ChunkRequest, RobotState, SCHEMA_VERSION,
    };
    // The test plays the robot driver and the policy; the daemon runs the matcher and planner.
    let mut s = start_with("reject", |config, _| {
        config.supervisor.roles = vec![Role::Matcher, Role::Planner];
    });
    let demo = expert_demo(&s.config);
    s.client.push_demo(1, &demo).unwrap();
    let services = Services::new(&s.config.instance, "test-driver").unwrap();
    let states = services
        .sender::<RobotState>(names::ROBOT_STATE, 4)
        .unwrap();
    let requests = services
        .subscriber::<ChunkRequest>(names::CHUNK_REQUEST, 8)
        .unwrap();
    let chunks = services
        .sender::<ActionChunk>(names::ACTION_CHUNK, 16)
        .unwrap();
    let commands = s.client.arm_commands().unwrap();
    let rest = demo[0].world_from_gripper;
    let state = |stamp| RobotState {
        header: MessageHeader::new(0, stamp),
        world_from_gripper: rest,
        ..RobotState::default()
    };
    // A chunk answering `r` that would carry the arm 10 cm down (onto the table) if executed.
    let answer = |r: &ChunkRequest| {
        let mut c = ActionChunk {
            header: MessageHeader::new(0, monotonic_nanos()),
            episode_id: r.episode_id,
            request_sequence: r.header.sequence,
            world_from_current: rest,
            count: 8,
            ..ActionChunk::default()
        };
        for (k, a) in c.actions.iter_mut().enumerate() {
            *a = Action {
                current_from_action: [0.0, 0.0, -0.0125 * (k + 1) as f32, 0.0, 0.0, 0.0, 1.0],
                gripper: -1.0,
            };
        }
        c
    };
    s.client.start_episode(1, &[1]).unwrap();
    // Runs `phase` seconds: a fresh state every 10 ms (unless `states_stop`), each request
    // answered by `respond`; returns the commands sent meanwhile.
    let run = |seconds: f64,
               states_stop: bool,
               respond: &mut dyn FnMut(&ChunkRequest) -> Option<ActionChunk>|
     -> Vec<ArmCommand> {
        let started = Instant::now();
        let mut sent = Vec::new();
        while started.elapsed().as_secs_f64() < seconds {
            if !states_stop {
                states.send(state(monotonic_nanos())).unwrap();
            }
            while let Some(r) = requests.receive().unwrap() {
                if let Some(c) = respond(r.payload()) {
                    chunks.send(c).unwrap();
                }
            }
            while let Some(c) = commands.receive().unwrap() {
                sent.push(*c.payload());
            }
            std::thread::sleep(Duration::from_millis(10));
        }
        sent
    };
    let moved = |c: &ArmCommand| {
        (0..3)
            .map(|i| (c.world_from_gripper[i] - rest[i]).powi(2))
            .sum::<f32>()
            .sqrt()
    };
    // Bad answers, in turn: a NaN pose, another schema version, a count over capacity, a zero
    // quaternion. The planner asks again after its chunk timeout; none is executed.
    let mut bad = 0u64;
    let held = run(4.0, false, &mut |r| {
        let mut c = answer(r);
        match bad % 4 {
            0 => c.actions[4].current_from_action[2] = f32::NAN,
            1 => c.header.schema_version = SCHEMA_VERSION + 1,
            2 => c.count = 9,
            _ => c.world_from_current[6] = 0.0,
        }
        bad += 1;
        Some(c)
    });
    assert!(bad >= 2, "only {bad} requests in 4 s");
    assert!(held.len() > 100, "{} commands", held.len());
    let farthest = held.iter().map(moved).fold(0.0f32, f32::max);
    assert!(
        farthest < 1e-3,
        "the arm moved {farthest} m on rejected chunks"
    );
    assert!(
        held.iter()
            .all(|c| c.world_from_gripper.iter().all(|v| v.is_finite()))
    );
    assert_eq!(held.last().unwrap().hold, hold::NO_CHUNK);
    let planner = beats_of(&s.client, role::PLANNER, Duration::from_millis(300));
    assert!(
        planner.last().unwrap().dropped >= bad,
        "rejections not counted"
    );
    // A good answer moves it: the bad ones above could have.
    let mut answered = false;
    let moving = run(1.5, false, &mut |r| {
        (!answered).then(|| {
            answered = true;
            answer(r)
        })
    });
    let farthest = moving.iter().map(moved).fold(0.0f32, f32::max);
    assert!(farthest > 0.02, "a valid chunk moved the arm {farthest} m");
    // One state stamped an hour ahead, then none: it is refused, so the last real state goes
    // stale and the arm holds saying so (it took the future state as fresh forever before).
    states
        .send(state(monotonic_nanos() + 3_600_000_000_000))
        .unwrap();
    let after = run(1.0, true, &mut |_| None);
    let last = after.last().unwrap();
    assert_eq!(last.hold, hold::STALE_STATE, "{last:?}");
    s.client.stop_episode(1).unwrap();
}

#[test]
fn the_policy_survives_a_thousand_malformed_graphs_and_counts_each() {
    use matching_ipc_schema::{
        GRAPH_FRAMES, GROUP_POINTS, KeypointFrame, KeypointGraphHeader, SCENE_NODES,
        SCHEMA_VERSION, drop_reason,
    };
    let s = start_with("graphs", |config, _| {
        config.supervisor.roles = vec![Role::Policy];
    });
    let services = Services::new(&s.config.instance, "test-matcher").unwrap();
    let graphs = services
        .pubsub_slice::<KeypointFrame, KeypointGraphHeader>(names::KEYPOINT_GRAPH, 2)
        .unwrap()
        .publisher_builder()
        .initial_max_slice_len(GRAPH_FRAMES)
        .allocation_strategy(matching_client::services::SLICE_ALLOCATION)
        .create()
        .unwrap();
    let notifier = services.notifier(names::KEYPOINT_GRAPH).unwrap();
    let before = beats_of(&s.client, role::POLICY, Duration::from_millis(300));
    let pid = before.last().unwrap().pid;
    let dropped_before = before.last().unwrap().dropped;
    // A small LCG: random content, and one defect per graph in turn.
    let mut state = 0x2545_f491_4f6c_dd1du64;
    let mut next = move || {
        state = state
            .wrapping_mul(6_364_136_223_846_793_005)
            .wrapping_add(1_442_695_040_888_963_407);
        (state >> 33) as u32
    };
    const GRAPHS: u64 = 1000;
    let mut last = *before.last().unwrap();
    // A policy that loses count fails the test by this time, not 500 waits later.
    let deadline = Instant::now() + Duration::from_secs(240);
    for i in 0..GRAPHS {
        let (demos, per_demo) = (1 + next() % 2, 1 + next() % 10);
        let mut frames = demos * per_demo + 1;
        let mut header = KeypointGraphHeader {
            header: MessageHeader::new(i, monotonic_nanos()),
            episode_id: u64::from(next()),
            scene_sequence: i,
            demo_count: demos,
            frames_per_demo: per_demo,
            node_count: next() % (SCENE_NODES as u32 + 1),
            ..KeypointGraphHeader::default()
        };
        let defect = i % 6;
        match defect {
            0 => header.header.schema_version = SCHEMA_VERSION + 1 + next() % 5,
            1 => header.demo_count = 3 + next() % 100,
            2 => frames -= 1,
            3 => header.header.capture_stamp_nanos += 3_600_000_000_000,
            _ => {}
        }
        let frames = (frames as usize).min(GRAPH_FRAMES);
        let corrupt = next() as usize % frames;
        let mut values = Vec::with_capacity(frames);
        for k in 0..frames {
            let mut f = KeypointFrame {
                world_from_gripper: [0.1, 0.0, 0.3, 0.0, 0.0, 0.0, 1.0],
                ..KeypointFrame::default()
            };
            for n in 0..16 {
                f.scene_valid[n] = (next() % 2) as u8;
                f.scene_nodes[n] = [0.01 * (next() % 10) as f32, 0.0, 0.05];
                f.group_len[n] = (next() % GROUP_POINTS as u32) as u8;
            }
            if k == corrupt {
                match defect {
                    4 => {
                        f.scene_valid[0] = 1;
                        f.scene_nodes[0][next() as usize % 3] = f32::NAN;
                    }
                    5 => f.world_from_gripper[next() as usize % 7] = f32::INFINITY,
                    _ => {}
                }
            }
            values.push(f);
        }
        let mut sample = graphs.loan_slice_uninit(frames).unwrap();
        *sample.user_header_mut() = header;
        sample.write_from_fn(|k| values[k]).send().unwrap();
        notifier.notify().unwrap();
        // The policy's inbox keeps the newest two graphs (a third overwrites the oldest): after
        // every two, wait until its heartbeat has counted them, so none is overwritten unseen
        // however loaded the machine is.
        if i % 2 == 1 || i + 1 == GRAPHS {
            while Instant::now() < deadline && last.dropped < dropped_before + i + 1 {
                if let Some(b) = s
                    .client
                    .status()
                    .unwrap()
                    .into_iter()
                    .rev()
                    .find(|b| b.role == role::POLICY)
                {
                    last = b;
                }
                std::thread::sleep(Duration::from_millis(2));
            }
        }
    }
    assert_eq!(last.pid, pid, "the policy was restarted");
    assert_eq!(
        last.dropped - dropped_before,
        GRAPHS,
        "each malformed graph counted once"
    );
    // Each counted under its reason in the heartbeat.
    let by_reason = last.dropped_by_reason;
    assert_eq!(
        by_reason.iter().map(|n| u64::from(*n)).sum::<u64>(),
        last.dropped
    );
    for reason in [
        drop_reason::UNKNOWN_VERSION,
        drop_reason::OVER_CAPACITY,
        drop_reason::COUNT_MISMATCH,
        drop_reason::FUTURE_STAMP,
    ] {
        assert!(
            by_reason[reason] > 100,
            "{}: {by_reason:?}",
            drop_reason::NAMES[reason]
        );
    }
}

#[test]
fn status_shows_every_role_and_stop_ends_the_daemon() {
    let s = start("status");
    let exe = matchingd_e2e::matchingd();
    let config = s._dir.path().join("matchingd.toml");
    let status = std::process::Command::new(exe)
        .args(["status", "--config"])
        .arg(&config)
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&status.stdout);
    assert!(status.status.success(), "{text}");
    for name in ["sim", "matcher", "policy", "planner"] {
        assert!(
            text.lines().any(|l| l.starts_with(name)),
            "{name} missing: {text}"
        );
    }
    let pid_file = matchingd::status_cmd::pid_path(&s.data_dir);
    assert!(pid_file.is_file());
    let stop = std::process::Command::new(exe)
        .args(["stop", "--config"])
        .arg(&config)
        .output()
        .unwrap();
    assert!(
        stop.status.success(),
        "{}",
        String::from_utf8_lossy(&stop.stderr)
    );
    assert!(!pid_file.exists(), "the supervisor left its pid file");
    // Nothing answers any more.
    let after = std::process::Command::new(exe)
        .args(["status", "--config"])
        .arg(&config)
        .output()
        .unwrap();
    assert_eq!(after.status.code(), Some(3), "status of a stopped daemon");
}

#[test]
fn without_a_config_run_status_stop_and_config_take_the_embedded_default() {
    if Path::new(matchingd::config::SYSTEM_CONFIG).exists() {
        eprintln!(
            "skipped: {} exists, so it is what run reads",
            matchingd::config::SYSTEM_CONFIG
        );
        return;
    }
    let home = tempfile::tempdir().unwrap();
    let exe = matchingd_e2e::matchingd();
    let command = |args: &[&str]| {
        let mut c = std::process::Command::new(exe);
        c.args(args)
            .env("HOME", home.path())
            .env_remove("XDG_STATE_HOME");
        c
    };
    /// Ends the daemon when the test fails before `stop`.
    struct Running(std::process::Child);
    impl Drop for Running {
        fn drop(&mut self) {
            let _ = self.0.kill();
            let _ = self.0.wait();
        }
    }
    let mut daemon = Running(
        command(&["run"])
            .stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::null())
            .spawn()
            .unwrap(),
    );
    let client = Client::connect(&Config::default().instance)
        .unwrap()
        .with_timeout(Duration::from_secs(30));
    wait_for_roles(&client, &ROLES, Duration::from_secs(90)).unwrap();
    let state = home.path().join(".local/state/matchingd");
    let written = Config::load(&state.join("matchingd.toml")).unwrap();
    assert_eq!(written.data_dir, state);
    let status = command(&["status"]).output().unwrap();
    assert!(
        status.status.success(),
        "{}",
        String::from_utf8_lossy(&status.stderr)
    );
    let printed = command(&["config"]).output().unwrap();
    let text = String::from_utf8(printed.stdout).unwrap();
    assert!(
        text.starts_with("# matchingd config: the embedded default"),
        "{text}"
    );
    assert_eq!(Config::parse(&text).unwrap(), written);
    let stop = command(&["stop"]).output().unwrap();
    assert!(
        stop.status.success(),
        "{}",
        String::from_utf8_lossy(&stop.stderr)
    );
    assert!(daemon.0.wait().unwrap().success());
}

fn client_policy_pid(client: &Client) -> Option<u32> {
    client
        .status()
        .unwrap()
        .into_iter()
        .rev()
        .find(|b| b.role == role::POLICY)
        .map(|b| b.pid)
}

/// The CPUs process `pid` may run on, as /proc lists them ("0", "0-1", "0,2").
fn cpus_allowed(pid: u32) -> String {
    std::fs::read_to_string(format!("/proc/{pid}/status"))
        .unwrap()
        .lines()
        .find_map(|l| l.strip_prefix("Cpus_allowed_list:"))
        .unwrap()
        .trim()
        .to_owned()
}

#[test]
fn roles_run_on_their_configured_cpus_and_wait_strategies() {
    use matchingd::config::WaitKind;
    let cpu = *matching_client::wait::pinned_cpus()
        .unwrap()
        .last()
        .unwrap();
    let mut s = start_with("sched", |config, _| {
        config.scheduling.policy.wait = WaitKind::SpinThenBlock;
        config.scheduling.policy.spin_us = 500;
        config.scheduling.policy.cpus = vec![cpu];
        config.scheduling.matcher.wait = WaitKind::SpinThenBlock;
        config.scheduling.planner.cpus = vec![cpu];
    });
    for role in [role::POLICY, role::PLANNER] {
        let pid = beats_of(&s.client, role, Duration::from_millis(300))
            .last()
            .unwrap()
            .pid;
        assert_eq!(cpus_allowed(pid), cpu.to_string(), "role {role}");
    }
    let outcome = run_episode(&mut s.client, &s.config, 5, Duration::from_secs(120)).unwrap();
    assert!(outcome.success, "the task failed with spinning roles");
}

#[test]
fn bad_scene_frames_are_dropped_and_counted_not_fatal() {
    let s = start("badframe");
    let services = Services::new(&s.config.instance, "test-bad-frames").unwrap();
    let publisher = services
        .pubsub_slice::<CloudPoint, SceneFrameHeader>(names::SCENE_FRAME, 2)
        .unwrap()
        .publisher_builder()
        .initial_max_slice_len(16)
        .create()
        .map_err(|e| ipc("publisher")(&e))
        .unwrap();
    let notifier = services.notifier(names::SCENE_FRAME).unwrap();
    let before = beats_of(&s.client, role::MATCHER, Duration::from_millis(300))
        .last()
        .unwrap()
        .dropped;
    for (schema, nan) in [(99, false), (matching_ipc_schema::SCHEMA_VERSION, true)] {
        let mut sample = publisher.loan_slice_uninit(4).unwrap();
        *sample.user_header_mut() = SceneFrameHeader {
            header: MessageHeader {
                schema_version: schema,
                ..MessageHeader::new(1, monotonic_nanos())
            },
            world_from_gripper: [0.0, 0.0, 0.3, 0.0, 0.0, 0.0, 1.0],
            ..SceneFrameHeader::default()
        };
        let sample = sample.write_from_fn(|i| CloudPoint {
            position_in_world: if nan && i == 2 {
                [f32::NAN; 3]
            } else {
                [0.5, 0.0, 0.0]
            },
            valid: 1,
            object_id: 3,
            anchor: NO_ANCHOR,
            ..CloudPoint::default()
        });
        sample.send().unwrap();
        notifier.notify().unwrap();
        std::thread::sleep(Duration::from_millis(200));
    }
    let after = beats_of(&s.client, role::MATCHER, Duration::from_millis(500));
    let last = after
        .last()
        .expect("the matcher stopped sending heartbeats");
    assert!(
        last.dropped >= before + 2,
        "dropped {} -> {}",
        before,
        last.dropped
    );
}

/// Runs the capture role (and a matcher) on `[capture]` `source` and `file`; asserts that it
/// publishes 3 scene frames of 3 cameras, each of `points_per_camera` points per camera and
/// some ground-truth anchors, and that the matcher drops none.
fn capture_publishes_frames(source: &str, file: &Path, points_per_camera: usize) {
    let dir = tempfile::tempdir().unwrap();
    let instance = format!("test-capture-{source}-{}", std::process::id());
    let config = format!(
        "instance = {instance:?}\ndata-dir = {:?}\n[supervisor]\nroles = [\"capture\", \"matcher\"]\n[capture]\nsource = {source:?}\nfile = {:?}\n",
        dir.path().join("data").display().to_string(),
        file.display().to_string()
    );
    let path = dir.path().join("matchingd.toml");
    std::fs::write(&path, config).unwrap();
    let _daemon = Daemon::start(matchingd_e2e::matchingd(), &path, None).unwrap();
    let client = Client::connect(&instance).unwrap();
    let services = Services::new(&instance, "test-capture-subscriber").unwrap();
    let frames = services
        .pubsub_slice::<CloudPoint, SceneFrameHeader>(names::SCENE_FRAME, 2)
        .unwrap()
        .subscriber_builder()
        .create()
        .map_err(|e| ipc("subscriber")(&e))
        .unwrap();
    wait_for_roles(
        &client,
        &[role::CAPTURE, role::MATCHER],
        Duration::from_secs(60),
    )
    .unwrap();
    let started = Instant::now();
    let mut seen = 0;
    while started.elapsed() < Duration::from_secs(30) && seen < 3 {
        if let Some(sample) = frames.receive().unwrap() {
            let header = sample.user_header();
            assert_eq!(header.camera_count, 3);
            assert_eq!(
                sample.payload().len(),
                3 * points_per_camera + header.anchor_points as usize
            );
            assert!(
                header.anchor_points > 0,
                "the replay carries the file's ground truth"
            );
            seen += 1;
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    assert_eq!(seen, 3, "the capture role published {seen} frames");
    let matcher = beats_of(&client, role::MATCHER, Duration::from_millis(300));
    assert_eq!(matcher.last().unwrap().dropped, 0);
}

#[test]
fn the_capture_role_replays_a_recorded_task_set_as_scene_frames() {
    let dir = tempfile::tempdir().unwrap();
    let dataset = matching_sim::dataset::DatasetConfig {
        sets: 1,
        realisations: 1,
        frames_per_trajectory: 4,
        width: 32,
        height: 24,
        ..Default::default()
    };
    matching_sim::dataset::generate(&dataset, dir.path(), 1, &|_, _| {}).unwrap();
    let file = dir.path().join(matching_sim::dataset::set_file_name(0));
    capture_publishes_frames("file", &file, 32 * 24);
}

#[test]
fn the_capture_role_replays_a_persisted_demo_as_scene_frames() {
    let dir = tempfile::tempdir().unwrap();
    let config = Config::default();
    let frames = expert_demo(&config);
    let mut writer = matchingd::demo_store::DemoWriter::create(dir.path(), 3).unwrap();
    for frame in &frames {
        writer.append(frame).unwrap();
    }
    let file = writer.finish().unwrap();
    let s = &config.sim.scenario;
    capture_publishes_frames("demo", &file, (s.width * s.height) as usize);
}

/// A recorded keypoint graph: its capture time (Unix nanoseconds) and its nodes' positions.
type RecordedGraph = (u64, Vec<[f32; 3]>);

/// The current keypoint graphs of a `run --record` file (every part), and the capture times of
/// its scene frames.
fn recorded_graphs(file: &Path) -> (Vec<RecordedGraph>, Vec<u64>) {
    use foxglove::{Decode, messages::PointCloud};
    let mut graphs = Vec::new();
    let mut frames = Vec::new();
    for part in (0..)
        .map(|part| matchingd::recorder::part_path(file, part))
        .take_while(|path| path.exists())
    {
        let bytes = std::fs::read(&part).unwrap();
        for message in mcap::MessageStream::new(&bytes).unwrap() {
            let message = message.unwrap();
            match message.channel.topic.as_str() {
                "/keypoint_graph/nodes" => {
                    let cloud = PointCloud::decode(&message.data[..]).unwrap();
                    let t = cloud.timestamp.unwrap();
                    let nodes = cloud
                        .data
                        .chunks_exact(cloud.point_stride as usize)
                        .map(|p| {
                            [0, 4, 8].map(|o| f32::from_le_bytes(p[o..o + 4].try_into().unwrap()))
                        })
                        .collect();
                    graphs.push((
                        u64::from(t.sec()) * 1_000_000_000 + u64::from(t.nsec()),
                        nodes,
                    ));
                }
                "/scene_frame" => {
                    let frame: matchingd::scene_messages::CapturedFrame =
                        serde_json::from_slice(&message.data).unwrap();
                    frames.push(frame.capture_unix_nanos);
                }
                _ => {}
            }
        }
    }
    (graphs, frames)
}

#[test]
fn a_recorded_episode_played_back_through_the_pipeline_gives_the_live_keypoint_graphs() {
    // On the robot (here the simulator): a demo episode, recorded.
    let mut live = start_recorded("replay-live", |_, _| {});
    let outcome = run_episode(&mut live.client, &live.config, 9, Duration::from_secs(120)).unwrap();
    assert!(outcome.success, "the live episode failed");
    let live_dir = live.data_dir.parent().unwrap().to_path_buf();
    let live_demos = live.data_dir.join("demos");
    drop(live.daemon);
    let recording = live_dir.join("episode.mcap");

    // On a laptop: no simulator; the capture role plays the recording back through the
    // matcher, policy and planner, with the robot's demos copied into its data-dir.
    let dir = tempfile::tempdir().unwrap();
    let mut config = Config {
        instance: format!("test-replay-{}", std::process::id()),
        data_dir: dir.path().join("data"),
        ..live.config.clone()
    };
    config.supervisor.roles = vec![Role::Capture, Role::Matcher, Role::Policy, Role::Planner];
    config.capture.source = matchingd::config::CaptureSource::Recording;
    config.capture.file = Some(recording.clone());
    std::fs::create_dir_all(config.data_dir.join("demos")).unwrap();
    for (_, demo) in matchingd::demo_store::list_demos(&live_demos).unwrap() {
        std::fs::copy(
            &demo,
            config
                .data_dir
                .join("demos")
                .join(demo.file_name().unwrap()),
        )
        .unwrap();
    }
    let path = dir.path().join("matchingd.toml");
    std::fs::write(&path, toml_of(&config).unwrap()).unwrap();
    let replayed = dir.path().join("replay.mcap");
    let daemon = Daemon::start(matchingd_e2e::matchingd(), &path, Some(&replayed)).unwrap();
    let client = Client::connect(&config.instance).unwrap();
    // The whole recording plays (the capture role counts each frame it publishes).
    let (live_graphs, live_frames) = recorded_graphs(&recording);
    let started = Instant::now();
    let mut published = 0;
    while started.elapsed() < Duration::from_secs(180) && published < live_frames.len() as u64 {
        for beat in client.status().unwrap() {
            if beat.role == role::CAPTURE {
                published = published.max(beat.processed);
            }
        }
        std::thread::sleep(Duration::from_millis(100));
    }
    assert_eq!(published, live_frames.len() as u64, "frames played back");
    // The matcher's last graphs of the replay are recorded too.
    std::thread::sleep(Duration::from_secs(2));
    drop(daemon);

    // The replay publishes each frame when its camera did, relative to the first: the frames'
    // capture times keep their spacing to the nanosecond, so one offset maps the replay's times
    // onto the live run's.
    let (replay_graphs, replay_frames) = recorded_graphs(&replayed);
    assert!(
        replay_frames.len() > 10,
        "{} replayed frames recorded",
        replay_frames.len()
    );
    let offset = (0..live_frames.len())
        .map(|j| live_frames[j].wrapping_sub(replay_frames[0]))
        .find(|offset| {
            replay_frames
                .iter()
                .take(10)
                .all(|t| live_frames.binary_search(&t.wrapping_add(*offset)).is_ok())
        })
        .expect("the replay's frames are the live frames, spaced alike");
    let live_by_time: std::collections::BTreeMap<u64, &Vec<[f32; 3]>> =
        live_graphs.iter().map(|(t, nodes)| (*t, nodes)).collect();
    let mut compared = 0;
    let mut worst = 0f32;
    for (t, nodes) in &replay_graphs {
        let Some(live_nodes) = live_by_time.get(&t.wrapping_add(offset)) else {
            continue;
        };
        assert_eq!(nodes.len(), live_nodes.len(), "nodes of the graph at {t}");
        for (a, b) in nodes.iter().zip(live_nodes.iter()) {
            let d = ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt();
            worst = worst.max(d);
        }
        compared += 1;
    }
    eprintln!(
        "{compared} graphs compared ({} live, {} replayed), nodes within {worst} m",
        live_graphs.len(),
        replay_graphs.len()
    );
    // Stated tolerance: the graph of the same frame has the same nodes within 1 mm. (Which
    // frames get a graph depends on the machine's load in either run — a matcher behind its
    // camera takes the newest frame — so the count asked for is modest.)
    assert!(
        compared >= 10,
        "{compared} of the live run's {} graphs found in the replay ({} replayed graphs)",
        live_graphs.len(),
        replay_graphs.len()
    );
    assert!(
        worst <= 1e-3,
        "nodes differ by up to {worst} m over {compared} graphs"
    );
}

#[test]
fn a_configured_checkpoint_runs_the_diffusion_policy() {
    use matching_policy::{
        checkpoint,
        network::{NetConfig, Network},
    };
    // An untrained network: the test is about the wiring (load, cache, sample, answer chunks on
    // time), not the task.
    let mut s = start_with("diffusion", |config, dir| {
        let path = dir.join("policy.safetensors");
        let net = Network::new(NetConfig::default(), 9).unwrap();
        checkpoint::save(&path, &net, &Default::default()).unwrap();
        config.policy.kind = PolicyKind::Learned;
        config.policy.checkpoint = Some(path);
    });
    let chunks = s.client.action_chunks().unwrap();
    // Eight seconds of the episode (an untrained policy does not finish the task).
    run_episode(&mut s.client, &s.config, 3, Duration::from_secs(8)).unwrap();
    let mut answered = 0;
    while let Some(c) = chunks.receive().unwrap() {
        if c.payload().episode_id == 3 {
            answered += 1;
            let a = c.payload().actions[0];
            assert!(a.current_from_action.iter().all(|v| v.is_finite()));
        }
    }
    assert!(
        answered >= 3,
        "only {answered} chunks from the diffusion policy"
    );
}

/// `policy.device = "gpu"`: `matchingd demo` succeeds with the learned policy on the first wgpu
/// adapter (Mesa's software Vulkan in CI), or, where none exists, on the CPU with the reason
/// logged. The lockstep clock makes the outcome independent of how slow the adapter is.
#[test]
fn on_the_gpu_the_learned_policy_drives_the_demo_to_success() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("matchingd.toml");
    std::fs::write(
        &path,
        "[policy]\nkind = \"learned\"\ndevice = \"gpu\"\n[sim]\nclock = \"lockstep\"\n",
    )
    .unwrap();
    let out = std::process::Command::new(matchingd_e2e::matchingd())
        .arg("demo")
        .arg("--config")
        .arg(&path)
        .arg("--out")
        .arg(dir.path().join("out"))
        .args(["--timeout-s", "300"])
        .output()
        .unwrap();
    let (stdout, stderr) = (
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr),
    );
    assert!(out.status.success(), "{stdout}\n{stderr}");
    assert!(stdout.contains("episode 1: SUCCESS"), "{stdout}");
    let ready = stderr
        .lines()
        .find(|l| l.contains("policy: ready"))
        .unwrap_or_else(|| panic!("no policy: ready line in\n{stderr}"));
    if ready.contains("device=\"cpu\"") {
        assert!(
            stderr.contains("policy.device = \"gpu\"") && stderr.contains("runs on the CPU"),
            "on the CPU without saying why:\n{stderr}"
        );
        eprintln!("no wgpu adapter here: the demo ran on the CPU fallback");
    } else {
        eprintln!("{ready}");
    }
}

/// Runs `matchingd eval ARGS --out OUT` and returns its results.json.
fn evaluate(args: &[&str], out: &Path) -> serde_json::Value {
    let status = std::process::Command::new(matchingd_e2e::matchingd())
        .arg("eval")
        .args(args)
        .arg("--out")
        .arg(out)
        .status()
        .unwrap();
    assert!(status.success());
    serde_json::from_str(&std::fs::read_to_string(out.join("results.json")).unwrap()).unwrap()
}

#[test]
fn a_tiny_evaluation_writes_a_table_and_json_that_agree() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("eval");
    let json = evaluate(
        &[
            "--episodes",
            "2",
            "--family",
            "pick-place",
            "--timeout-s",
            "45",
            "--policy",
            "retarget",
            // Both at once, each through its own daemon.
            "--jobs",
            "2",
        ],
        &out,
    );
    let episodes = json["episodes"].as_array().unwrap();
    assert_eq!(episodes.len(), 2);
    assert_eq!(json["policy"], "retarget");
    let successes = episodes.iter().filter(|e| e["success"] == true).count();
    let table = std::fs::read_to_string(out.join("results.md")).unwrap();
    let all = table.lines().find(|l| l.contains("| all |")).unwrap();
    assert!(
        all.contains(&format!("({successes}/2)")),
        "{all} vs {successes} in the JSON"
    );
    assert!(
        table.contains("| layout-easy | retarget | pick-place |"),
        "{table}"
    );
    assert!(out.join("results.svg").exists());
    // Distinct task seeds, each episode replayable from its index, in episode order.
    assert_ne!(episodes[0]["task_seed"], episodes[1]["task_seed"]);
    assert_eq!(episodes[0]["episode"], 0);
    assert_eq!(episodes[1]["episode"], 1);
    // What the simulator traced of each: a success is classed so, a failure by its cause, and
    // the expert's pick-place grasps the object it places.
    for e in episodes {
        let outcome = &e["outcome"];
        assert_eq!(outcome["class"] == "success", e["success"] == true, "{e}");
        assert_eq!(outcome["expert_grasped"], serde_json::json!([0]), "{e}");
        assert!(outcome["steps"].as_u64().unwrap() > 0, "{e}");
    }
}

#[test]
fn a_lockstep_evaluation_reproduces_each_episode_exactly() {
    let dir = tempfile::tempdir().unwrap();
    let run = |name: &str| {
        evaluate(
            &[
                "--episodes",
                "1",
                "--family",
                "pick-place",
                "--timeout-s",
                "20",
                "--clock",
                "lockstep",
                "--seeds",
                "test",
                // The diffusion policy (its sampler's noise) on the built-in checkpoint.
                "--policy",
                "learned",
            ],
            &dir.path().join(name),
        )
    };
    let (first, second) = (run("first"), run("second"));
    // Same outcome at the same simulated millisecond, though the two runs met the machine
    // in other states. The simulator's trace too, to the command, when the task succeeds (it
    // ends there); a failed episode's trace runs until the stop arrives, a few simulated
    // periods after the time limit, so only its class must agree.
    let (mut first_episodes, mut second_episodes) =
        (first["episodes"].clone(), second["episodes"].clone());
    let (a, b) = (
        first_episodes[0]["outcome"].take(),
        second_episodes[0]["outcome"].take(),
    );
    assert_eq!(first_episodes, second_episodes);
    if first_episodes[0]["success"] == true {
        assert_eq!(a, b);
    } else {
        assert_eq!(a["class"], b["class"]);
    }
    let episode = &first["episodes"][0];
    assert_eq!(episode["task_seed"], 7_000_000);
    let seconds = episode["seconds"].as_f64().unwrap();
    assert!(seconds > 0.0 && seconds <= 20.0, "{seconds}");
    assert_eq!(first["clock"], "lockstep");
    assert_eq!(first["seeds"], "test");
    assert_eq!(first["checkpoint_sha256"].as_str().unwrap().len(), 64);
    assert!(first["commit"].as_str().is_some_and(|c| !c.is_empty()));
    let wilson = first["success"]["wilson95"].as_array().unwrap();
    assert!(wilson[0].as_f64().unwrap() <= wilson[1].as_f64().unwrap());
}

#[test]
fn in_joint_mode_the_arm_executes_ik_joint_targets_and_the_task_succeeds() {
    use matching_planner::robot::Robot;
    let mut s = start_with("arm", |config, _| {
        config.planner.robot = Some("generic6".into());
        config.sim.execute = Execute::Joints;
    });
    let commands = s.client.arm_commands().unwrap();
    let services = Services::new(&s.config.instance, "test-arm-states").unwrap();
    let states = services
        .subscriber::<matching_ipc_schema::RobotState>(names::ROBOT_STATE, 4)
        .unwrap();
    // The simulated arm moves only by the joint targets' forward kinematics.
    let outcome = run_episode(&mut s.client, &s.config, 4, Duration::from_secs(120)).unwrap();
    assert!(
        outcome.success,
        "the task did not succeed in joint mode within {:.0} s",
        outcome.seconds
    );
    let arm = Robot::generic6();
    let mut state = None;
    while let Some(x) = states.receive().unwrap() {
        state = Some(*x.payload());
    }
    let state = state.expect("robot state");
    assert_eq!(state.joint_count, 6, "the robot state carries the joints");
    let q: Vec<f64> = state.joints[..6].iter().map(|v| f64::from(*v)).collect();
    let at = arm.forward_pose(&q).unwrap();
    let reported = matching_geometry::pose::pose_from_array(&state.world_from_gripper);
    assert!((at.translation - reported.translation).length() < 1e-4);
    let mut checked = 0;
    let mut errors = Vec::new();
    let mut last: Option<(u64, Vec<f64>)> = None;
    while let Some(c) = commands.receive().unwrap() {
        let c = *c.payload();
        // A held command's joints stay at the last reachable target while its pose is the
        // unreachable setpoint (the planner's contract): only commands that move are compared.
        if c.episode_id != 4 || c.joint_count == 0 || c.hold != 0 {
            continue;
        }
        assert_eq!(c.joint_count, 6);
        let q: Vec<f64> = c.joint_targets[..6].iter().map(|v| f64::from(*v)).collect();
        for (v, j) in q.iter().zip(&arm.joints) {
            assert!(
                *v >= j.lower - 1e-6 && *v <= j.upper + 1e-6,
                "{} out of its limits",
                j.name
            );
        }
        // The joints follow the commanded pose: the joint limiter keeps them one step behind,
        // further while it ramps up under its acceleration limit or when late controller ticks
        // (CI load) make the setpoint jump, so the typical command, not every one, is close.
        let reached = arm.forward_pose(&q).unwrap();
        let target = matching_geometry::pose::pose_from_array(&c.world_from_gripper);
        errors.push((reached.translation - target.translation).length());
        // Commands respect the joints' velocity limits (100 Hz; a gap in the sequence numbers
        // allows that many periods).
        if let Some((sequence, previous)) = &last {
            let periods = (c.header.sequence - sequence) as f64;
            for ((a, b), j) in q.iter().zip(previous).zip(&arm.joints) {
                assert!(
                    (a - b).abs() <= j.velocity * 0.01 * periods + 1e-4,
                    "{} too fast",
                    j.name
                );
            }
        }
        last = Some((c.header.sequence, q));
        checked += 1;
    }
    assert!(checked > 50, "only {checked} commands with joint targets");
    errors.sort_by(f32::total_cmp);
    let median = errors[errors.len() / 2];
    assert!(
        median < 0.02,
        "the joint targets' FK is a median {median} m from the commanded pose (worst {} m)",
        errors[errors.len() - 1]
    );
}

#[test]
fn a_recording_that_cannot_be_written_stops_the_daemon_with_the_reason() {
    let dir = tempfile::tempdir().unwrap();
    let taken = dir.path().join("episode.mcap");
    std::fs::write(&taken, b"someone else's recording").unwrap();
    let config = Config {
        instance: format!("test-recfail-{}", std::process::id()),
        data_dir: dir.path().join("data"),
        ..Config::default()
    };
    let path = dir.path().join("matchingd.toml");
    std::fs::write(&path, toml_of(&config).unwrap()).unwrap();
    let out = std::process::Command::new(matchingd_e2e::matchingd())
        .arg("run")
        .arg("--config")
        .arg(&path)
        .arg("--record")
        .arg(&taken)
        .output()
        .unwrap();
    assert!(!out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        stderr.contains("episode.mcap") && stderr.contains("exists"),
        "{stderr}"
    );
    // Nothing was overwritten.
    assert_eq!(std::fs::read(&taken).unwrap(), b"someone else's recording");
}

/// The messages the supervisor sends to a fake systemd notify socket until `until` holds of them
/// or `wait` runs out.
fn notifications(
    socket: &std::os::unix::net::UnixDatagram,
    wait: Duration,
    mut until: impl FnMut(&[String]) -> bool,
) -> Vec<String> {
    let started = Instant::now();
    let mut got = Vec::new();
    let mut buffer = [0u8; 512];
    while started.elapsed() < wait && !until(&got) {
        if let Ok(n) = socket.recv(&mut buffer) {
            got.extend(
                String::from_utf8_lossy(&buffer[..n])
                    .lines()
                    .map(str::to_string),
            );
        }
    }
    got
}

#[test]
fn under_systemd_the_supervisor_signals_ready_pets_the_watchdog_and_says_when_it_stops() {
    let dir = tempfile::tempdir().unwrap();
    let mut config = Config {
        instance: format!("test-notify-{}", std::process::id()),
        data_dir: dir.path().join("data"),
        ..Config::default()
    };
    config.policy.kind = PolicyKind::Retarget;
    let path = dir.path().join("matchingd.toml");
    std::fs::write(&path, toml_of(&config).unwrap()).unwrap();
    // What systemd gives a Type=notify unit with WatchdogSec=1.
    let socket_path = dir.path().join("notify.sock");
    let socket = std::os::unix::net::UnixDatagram::bind(&socket_path).unwrap();
    socket
        .set_read_timeout(Some(Duration::from_millis(200)))
        .unwrap();
    let mut child = std::process::Command::new(matchingd_e2e::matchingd())
        .args(["run", "--config"])
        .arg(&path)
        .env("NOTIFY_SOCKET", &socket_path)
        .env("WATCHDOG_USEC", "1000000")
        .spawn()
        .unwrap();

    let ready = |got: &[String]| got.iter().any(|m| m == "READY=1");
    let before_ready = notifications(&socket, Duration::from_secs(120), ready);
    assert!(ready(&before_ready), "no READY=1: {before_ready:?}");
    assert!(
        !before_ready.iter().any(|m| m == "WATCHDOG=1"),
        "the watchdog is petted only once every role is up: {before_ready:?}"
    );
    // Pets at half the watchdog period: at least 3 in 2.5 s.
    let started = Instant::now();
    let pets = |got: &[String]| got.iter().filter(|m| *m == "WATCHDOG=1").count() >= 3;
    let petted = notifications(&socket, Duration::from_secs(5), pets);
    assert!(pets(&petted), "{petted:?}");
    assert!(
        started.elapsed() < Duration::from_millis(2_500),
        "{:?}",
        started.elapsed()
    );

    let stop = std::process::Command::new(matchingd_e2e::matchingd())
        .args(["stop", "--config"])
        .arg(&path)
        .output()
        .unwrap();
    assert!(
        stop.status.success(),
        "{}",
        String::from_utf8_lossy(&stop.stderr)
    );
    let stopping = |got: &[String]| got.iter().any(|m| m == "STOPPING=1");
    let last = notifications(&socket, Duration::from_secs(10), stopping);
    assert!(stopping(&last), "no STOPPING=1: {last:?}");
    let status = child.wait().unwrap();
    assert!(status.success(), "{status:?}");
}

/// A TCP port nothing listens on now.
fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

#[test]
fn the_live_view_serves_every_recorded_channel_to_a_foxglove_client() {
    use foxglove::{Decode, messages::PointCloud};
    use tungstenite::{Message, client::IntoClientRequest};

    let port = free_port();
    let s = start_with("live", |config, _| {
        config.live_view.enabled = true;
        config.live_view.port = port;
    });
    let mut request = format!("ws://127.0.0.1:{port}")
        .into_client_request()
        .unwrap();
    request
        .headers_mut()
        .insert("Sec-WebSocket-Protocol", "foxglove.sdk.v1".parse().unwrap());
    let (mut socket, _) = tungstenite::connect(request).unwrap();
    if let tungstenite::stream::MaybeTlsStream::Plain(tcp) = socket.get_mut() {
        tcp.set_read_timeout(Some(Duration::from_secs(30))).unwrap();
    }
    // The server introduces itself and advertises its channels, then sends what we subscribe to.
    let mut topics = std::collections::BTreeMap::<u64, String>::new();
    while topics.is_empty() {
        if let Message::Text(text) = socket.read().unwrap() {
            let message: serde_json::Value = serde_json::from_str(&text).unwrap();
            if message["op"] == "advertise" {
                for channel in message["channels"].as_array().unwrap() {
                    topics.insert(
                        channel["id"].as_u64().unwrap(),
                        channel["topic"].as_str().unwrap().to_owned(),
                    );
                }
            }
        }
    }
    let subscriptions: Vec<serde_json::Value> = topics
        .keys()
        .map(|id| serde_json::json!({"id": id, "channelId": id}))
        .collect();
    socket
        .send(Message::Text(
            serde_json::json!({"op": "subscribe", "subscriptions": subscriptions})
                .to_string()
                .into(),
        ))
        .unwrap();
    // An episode runs meanwhile, so the pipeline's channels have traffic too.
    let (instance, config) = (s.config.instance.clone(), s.config.clone());
    let episode = std::thread::spawn(move || {
        let mut client = Client::connect(&instance)
            .unwrap()
            .with_timeout(Duration::from_secs(30));
        run_episode(&mut client, &config, 11, Duration::from_secs(120)).unwrap()
    });
    let expected = [
        "/camera_0/points",
        "/camera_0/image",
        "/camera_0/calibration",
        "/tf",
        "/ground_truth/anchors",
        "/scene_frame",
        "/episode",
        "/robot_state",
        "/arm_command",
        "/arm_command/target",
        "/keypoint_graph/nodes",
        "/action_chunk/poses",
    ];
    assert_eq!(
        topics.len(),
        expected.len() + 3 * (matching_ipc_schema::MAX_CAMERAS - 1),
        "every channel is one of these (per camera for the first three): {topics:?}"
    );
    let mut received = std::collections::BTreeSet::new();
    let started = Instant::now();
    while !expected.iter().all(|t| received.contains(*t)) {
        assert!(
            started.elapsed() < Duration::from_secs(120),
            "received only {received:?} of {expected:?}"
        );
        let Message::Binary(data) = socket.read().unwrap() else {
            continue;
        };
        // Message data: opcode 1, subscription id (u32 LE), log time (u64 LE), the message.
        if data.first() != Some(&1) {
            continue;
        }
        let subscription = u32::from_le_bytes(data[1..5].try_into().unwrap());
        let topic = &topics[&u64::from(subscription)];
        if topic == "/camera_0/points" {
            let cloud = PointCloud::decode(&data[13..]).unwrap();
            assert_eq!(cloud.frame_id, "world");
            assert!(cloud.point_stride > 0 && !cloud.data.is_empty());
        }
        received.insert(topic.clone());
    }
    episode.join().unwrap();
    drop(s);
}

/// `child`'s exit status once it has exited, waiting at most `limit`; `None` while it runs.
fn exit_within(
    child: &mut std::process::Child,
    limit: Duration,
) -> Option<std::process::ExitStatus> {
    let until = Instant::now() + limit;
    loop {
        let exited = child.try_wait().unwrap();
        if exited.is_some() || Instant::now() >= until {
            return exited;
        }
        std::thread::sleep(Duration::from_millis(50));
    }
}

/// The shared-memory segments (files under `/dev/shm`) whose names start with `prefix`.
fn segments(prefix: &str) -> Vec<PathBuf> {
    std::fs::read_dir("/dev/shm")
        .unwrap()
        .flatten()
        .filter(|e| e.file_name().to_string_lossy().starts_with(prefix))
        .map(|e| e.path())
        .collect()
}

#[test]
fn a_daemon_killed_while_creating_its_services_does_not_hang_the_next_start() {
    // Its own iceoryx2 root and prefix (iceoryx2 reads `config/iceoryx2.toml` from the working
    // directory first), so that no other test's node cleans up the dead nodes made here.
    let dir = tempfile::tempdir().unwrap();
    let prefix = format!("iox2hang{}_", std::process::id());
    std::fs::create_dir_all(dir.path().join("config")).unwrap();
    std::fs::write(
        dir.path().join("config/iceoryx2.toml"),
        format!(
            "[global]\nroot-path = \"{}/iox/\"\nprefix = \"{prefix}\"\n",
            dir.path().display()
        ),
    )
    .unwrap();
    let config = Config {
        instance: format!("test-hang-{}", std::process::id()),
        data_dir: dir.path().join("data"),
        supervisor: matchingd::config::SupervisorConfig {
            roles: vec![Role::Sim],
            ..Default::default()
        },
        ..Config::default()
    };
    let path = dir.path().join("matchingd.toml");
    std::fs::write(&path, toml_of(&config).unwrap()).unwrap();
    let exe = matchingd_e2e::matchingd();
    // `status` succeeds once a role answers; a status whose own node hangs counts as not yet.
    let serving = || {
        let mut status = std::process::Command::new(exe)
            .args(["status", "--config"])
            .arg(&path)
            .current_dir(dir.path())
            .stdout(std::process::Stdio::null())
            .spawn()
            .unwrap();
        let exited = exit_within(&mut status, Duration::from_secs(10));
        if exited.is_none() {
            status.kill().ok();
            status.wait().ok();
        }
        exited.is_some_and(|s| s.success())
    };
    // Each daemon in a process group of its own: one SIGKILL ends the supervisor and its role.
    let log = dir.path().join("daemon.log");
    let start = || {
        use std::os::unix::process::CommandExt;
        std::process::Command::new(exe)
            .args(["run", "--config"])
            .arg(&path)
            .current_dir(dir.path())
            .process_group(0)
            .stderr(std::fs::File::create(&log).unwrap())
            .spawn()
            .unwrap()
    };
    let kill_group = |daemon: &std::process::Child| {
        let group = rustix::process::Pid::from_raw(daemon.id() as i32).unwrap();
        rustix::process::kill_process_group(group, rustix::process::Signal::KILL).ok();
    };
    let wait_serving = |daemon: &mut std::process::Child| {
        let until = Instant::now() + Duration::from_secs(60);
        while Instant::now() < until {
            if serving() {
                return true;
            }
            assert!(daemon.try_wait().unwrap().is_none(), "the daemon exited");
        }
        false
    };
    let mut first = start();
    assert!(wait_serving(&mut first), "the first daemon never served");
    // SIGKILL leaves the supervisor's and the role's nodes dead; emptying their services'
    // segments, write-only as iceoryx2 creates them, leaves what a kill between `shm_open` and
    // `ftruncate` leaves.
    kill_group(&first);
    first.wait().unwrap();
    std::thread::sleep(Duration::from_millis(500));
    let emptied: Vec<PathBuf> = segments(&prefix)
        .into_iter()
        .filter(|p| p.to_string_lossy().ends_with(".dynamic"))
        .collect();
    assert!(!emptied.is_empty(), "no service segment of {prefix} left");
    for segment in &emptied {
        let file = std::fs::OpenOptions::new()
            .write(true)
            .open(segment)
            .unwrap();
        file.set_len(0).unwrap();
        file.set_modified(std::time::SystemTime::now() - Duration::from_secs(10))
            .unwrap();
        use std::os::unix::fs::PermissionsExt;
        std::fs::set_permissions(segment, std::fs::Permissions::from_mode(0o200)).unwrap();
    }
    let mut second = start();
    let served = wait_serving(&mut second);
    if !served {
        kill_group(&second);
    }
    rustix::process::kill_process(
        rustix::process::Pid::from_raw(second.id() as i32).unwrap(),
        rustix::process::Signal::TERM,
    )
    .ok();
    let ended = exit_within(&mut second, Duration::from_secs(15));
    kill_group(&second);
    second.wait().unwrap();
    let log = std::fs::read_to_string(&log).unwrap();
    for segment in segments(&prefix) {
        std::fs::remove_file(segment).ok();
    }
    assert!(served, "the second daemon never served: {log}");
    assert!(
        ended.is_some_and(|s| s.success()),
        "the second daemon did not stop on SIGTERM ({ended:?}): {log}"
    );
    assert!(log.contains("never sized"), "{log}");
}

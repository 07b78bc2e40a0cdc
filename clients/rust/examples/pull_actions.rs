//! Prints the arm commands of a running daemon: `cargo run -p matching-client --example pull_actions -- [INSTANCE]`.

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let instance = std::env::args().nth(1).unwrap_or_else(|| "default".into());
    let client = matching_client::Client::connect(&instance)?;
    let commands = client.arm_commands()?;
    let started = std::time::Instant::now();
    while started.elapsed() < std::time::Duration::from_secs(10) {
        while let Some(sample) = commands.receive()? {
            let c = sample.payload();
            println!(
                "episode {} target {:?} close {} hold {} deadline {}",
                c.episode_id,
                &c.world_from_gripper[..3],
                c.gripper_close,
                c.hold,
                c.deadline_nanos
            );
        }
        std::thread::sleep(std::time::Duration::from_millis(10));
    }
    Ok(())
}

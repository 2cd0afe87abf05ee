//! `lamina-trigger-sim`: serves a simulated lamina-trigger board on a
//! pseudo-terminal until standard input closes (Ctrl-D) or the process is
//! killed. Point lamina at it with the printed selector, e.g.
//! `[rig] trigger = "serial:path=/dev/pts/5"`.

use std::io::Read;

fn main() -> std::io::Result<()> {
    let sim = lamina_driver_serial::SimulatedController::spawn()?;
    println!("{}", sim.selector());
    eprintln!("serving a simulated lamina-trigger board; close stdin (Ctrl-D) to stop");
    let mut sink = Vec::new();
    std::io::stdin().read_to_end(&mut sink)?;
    let s = sim.status();
    eprintln!("stopped: {} pulses, {} errors", s.count, s.errors);
    Ok(())
}

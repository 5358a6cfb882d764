//! Debug helper: plans one synthetic incident with both assigners and prints the result.
//! Arguments: show seed, visible drones, spares, t_end fraction, fallen, parked, seed.
use showguard_recovery::*;
fn main() -> Result<(), Box<dyn std::error::Error>> {
    tracing_subscriber::fmt()
        .with_env_filter(tracing_subscriber::EnvFilter::from_default_env())
        .with_writer(std::io::stderr)
        .init();
    let a: Vec<String> = std::env::args().skip(1).collect();
    let num = |i: usize, d: f64| a.get(i).and_then(|x| x.parse::<f64>().ok()).unwrap_or(d);
    let show = showguard_shared::showgen::generate(&showguard_shared::showgen::GenerateParams {
        drones: num(1, 500.0) as usize,
        spares: Some(num(2, 125.0) as usize),
        seed: num(0, 1.0) as u64,
        ..Default::default()
    })?;
    let grid = showguard_shared::grid::Grid::new(*show.stage(), Default::default())?;
    let n = show.n_steps() as f64;
    let t_end = a
        .get(3)
        .map_or(show.n_steps() / 2, |_| (n * (0.2 + 0.6 * num(3, 0.5))) as usize) as u32;
    let (fallen, parked) = bench::synthetic_incident(
        &show,
        t_end,
        num(4, 25.0) as usize,
        num(5, 25.0) as usize,
        num(6, 1.0) as u64,
    );
    let input = RecoveryInput::from_incident(
        &show,
        &grid,
        Default::default(),
        Default::default(),
        t_end,
        t_end,
        &fallen,
        &parked,
    )?;
    for a in [Assigner::Bottleneck, Assigner::Greedy] {
        let t = std::time::Instant::now();
        let plan = plan_recovery(
            &input,
            &RecoveryParams {
                assigner: a,
                ..Default::default()
            },
        )?;
        println!(
            "{a:?} {:?} {:?} {:?} unfilled {:?}",
            t.elapsed(),
            plan.collision,
            plan.metrics,
            plan.unfilled
        );
        let t = std::time::Instant::now();
        println!(
            "shared check {:?} {:?}",
            plan.merged_formation(&input)
                .check_collision_free(&grid, &input.body),
            t.elapsed()
        );
    }
    Ok(())
}

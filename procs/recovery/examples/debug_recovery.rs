//! Debug helper: plans the bench incident once and prints the collision result.
use showguard_recovery::*;
fn main() -> Result<(), Box<dyn std::error::Error>> {
    tracing_subscriber::fmt()
        .with_env_filter(tracing_subscriber::EnvFilter::from_default_env())
        .with_writer(std::io::stderr)
        .init();
    let p = bench::BenchParams::default();
    let show = showguard_shared::showgen::generate(&showguard_shared::showgen::GenerateParams {
        drones: p.drones,
        spares: Some(p.spares),
        seed: p.seed,
        ..Default::default()
    })?;
    let grid = showguard_shared::grid::Grid::new(*show.stage(), Default::default())?;
    let t_end = (show.n_steps() / 2) as u32;
    let (fallen, parked) = bench::synthetic_incident(&show, t_end, p.fallen, p.parked, p.seed);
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
        println!("{a:?} {:?} {:?} {:?}", t.elapsed(), plan.collision, plan.metrics);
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

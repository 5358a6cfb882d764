//! Runs the recovery bench and prints its JSON report (`showguard bench recovery` is the
//! CLI of the same function).

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut params = showguard_recovery::bench::BenchParams::default();
    if let Some(seed) = std::env::args().nth(1) {
        params.seed = seed.parse()?;
    }
    let report = showguard_recovery::bench::bench(&params)?;
    println!("{}", serde_json::to_string_pretty(&report)?);
    Ok(())
}

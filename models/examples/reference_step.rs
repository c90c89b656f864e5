//! Prints the reference net's training-step timings (cogmap ops and stock candle) as JSON lines.
//! Usage: `cargo run --release -p cogmap-models --example reference_step -- [threads] [steps] [cogmap|stock|both]`.

use cogmap_models::bench::{RefImpl, reference_step_with};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().collect();
    let threads = args.get(1).map(|s| s.parse()).transpose()?.unwrap_or(2);
    let steps = args.get(2).map(|s| s.parse()).transpose()?.unwrap_or(20);
    let which = args.get(3).map(String::as_str).unwrap_or("both");
    let imps: &[RefImpl] = match which {
        "cogmap" => &[RefImpl::Cogmap],
        "stock" => &[RefImpl::StockCandle],
        _ => &[RefImpl::Cogmap, RefImpl::StockCandle],
    };
    for &imp in imps {
        println!("{}", serde_json::to_string(&reference_step_with(imp, threads, steps)?)?);
    }
    Ok(())
}

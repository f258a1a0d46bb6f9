//! `cargo run -p piggyback-sim --example inspect -- FILE.mcap [OUT_DIR N...]`: message counts
//! and bytes per topic; with OUT_DIR, writes frames number N… there as JPEG.
#![allow(clippy::unwrap_used, clippy::expect_used)] // test and bench code: a panic is the failure report

use std::collections::BTreeMap;

use piggyback_proto::pb;
use piggyback_recording::Reader;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let path = args.first().ok_or("usage: inspect FILE.mcap [OUT_DIR N...]")?;
    let r = Reader::open(path)?;
    let mut stats: BTreeMap<String, (u64, u64)> = BTreeMap::new();
    let want: Vec<u64> = args.iter().skip(2).filter_map(|a| a.parse().ok()).collect();
    let mut frame_i = 0u64;
    let mut first_last = (u64::MAX, 0u64);
    for m in r.messages()? {
        let m = m?;
        let e = stats.entry(m.topic.to_string()).or_default();
        e.0 += 1;
        e.1 += m.data.len() as u64;
        first_last.0 = first_last.0.min(m.log_time_ns);
        first_last.1 = first_last.1.max(m.log_time_ns);
        if &*m.topic == piggyback_proto::names::FRAME.mcap {
            if want.contains(&frame_i) {
                let f: pb::Frame = m.decode(r.path())?;
                let out = std::path::Path::new(&args[1]).join(format!("frame-{frame_i:05}.png"));
                let img = image::load_from_memory(&f.data)?;
                img.save(out)?;
            }
            frame_i += 1;
        }
    }
    println!("{path}: {} bytes, {:.1} s", r.len(), (first_last.1 - first_last.0) as f64 * 1e-9);
    for (t, (n, b)) in &stats {
        println!("{t:28} {n:8} msgs {b:12} bytes");
    }
    for (k, v) in r.metadata()? {
        println!("metadata {k}: {} keys", v.len());
        // The run schedule's truth (recordings with several runs or pauses).
        for key in ["runs", "pauses"] {
            if let Some(j) = v.get(key) {
                println!("  {key}: {j}");
            }
        }
    }
    Ok(())
}

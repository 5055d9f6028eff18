//! Rewrites `schemas/golden/` from `ccqd_schemas::golden`. Run after a
//! deliberate protocol change: `cargo run -p ccqd-schemas --example write_golden`.
fn main() -> std::io::Result<()> {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("golden");
    std::fs::create_dir_all(&dir)?;
    for (name, bytes, json) in ccqd_schemas::golden::all() {
        std::fs::write(dir.join(format!("{name}.msgpack")), &bytes)?;
        std::fs::write(dir.join(format!("{name}.json")), json)?;
        println!("wrote golden/{name}.msgpack ({} bytes)", bytes.len());
    }
    Ok(())
}

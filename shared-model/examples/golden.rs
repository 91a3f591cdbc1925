//! Regenerate `shared-model/tests/golden/{model.bin,vectors.txt}`.
//!
//! `cargo run -p shared-model --features std --example golden`
use std::path::Path;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/golden");
    std::fs::create_dir_all(&dir)?;
    let model = shared_model::golden::golden_model_bytes()?;
    let vectors = shared_model::golden::golden_vectors(&model)?;
    std::fs::write(dir.join("model.bin"), &model)?;
    std::fs::write(dir.join("vectors.txt"), &vectors)?;
    println!("wrote {} model bytes and {} vectors to {}", model.len(), vectors.lines().count(), dir.display());
    Ok(())
}

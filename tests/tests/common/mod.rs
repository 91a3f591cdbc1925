//! Helpers shared by the integration tests.

use std::path::Path;
use std::sync::Arc;

use host_trainer::config::TrainConfig;
use host_trainer::rl::sac::Sac;
use rand::SeedableRng;

/// A committed agent of `tests/fixtures/` (written by `host-trainer export-actor`).
pub fn agent(name: &str) -> Arc<Sac> {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures").join(name);
    let cfg: TrainConfig = host_trainer::agents::train::load_config(&dir).unwrap();
    let sac = Sac::new(&cfg, &mut rand_chacha::ChaCha8Rng::seed_from_u64(0)).unwrap();
    sac.load_actor(&dir.join("actor.safetensors")).unwrap();
    Arc::new(sac)
}

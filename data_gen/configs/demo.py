"""``make data``: the four scenarios at 64x64, 300-frame episodes (issue 3: 300-600), on a 2-core CPU."""

CONFIG = {
    # SimConfig preset the `sim` section starts from: "demo" (SimConfig.demo()) or "paper".
    "sim_preset": "demo",
    # Episodes generated per scenario; they go into ceil(episodes / episodes_per_archive) archives.
    # 32: the demo world model's step prior learns 8 by heart (docs/results.md, eleventh session).
    # 32 x 300 frames x 4 scenarios = 38,400 frames (docs/results.md, "make data with 300-frame episodes").
    "episodes_per_scenario": 32,
    # Episodes per <scenario>_<NN>.zip (the last archive of a scenario may hold fewer).
    # 2 per archive -> 16 archives per scenario: the trainers hold out every 4th for evaluation.
    "episodes_per_archive": 2,
    # Environments simulated together (SimConfig.batch_size) = episodes per record_episodes call;
    # a call may span consecutive archives of one scenario, never two scenarios. Host memory per call
    # ~ batch_size x one episode's arrays.
    "batch_size": 16,
    # Config seed: episode seeds are derive_seed(seed, scenario, episode index) (SHA-256).
    "seed": 0,
    # Episode arrays in the zip: "deflate" (images compress well) or "stored" (memory-mappable).
    "compression": "deflate",
    # zlib level for "deflate" (1: fast; 6-9 gain little on rendered images).
    "compress_level": 1,
    # Run the validator over the output folder at the end and print its summary.
    "validate": True,
    # SimConfig overrides on top of the preset (every SimConfig field, `splat` as a sub-section,
    # can be --set, e.g. --set sim.frames_per_episode=32; batch_size is the top-level key).
    # 300 recorded frames per episode: the low end of the paper's 300-600 (SimConfig.demo() has 64,
    # which make demo keeps for its 15-minute budget).
    "sim": {"frames_per_episode": 300},
}

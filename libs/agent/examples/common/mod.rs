//! What the in-process examples share: the allocator the nodes use, and settings read from the
//! environment.

#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

/// The environment variable `name` parsed, or `default` when it is unset or unparsable.
pub fn env<T: std::str::FromStr>(name: &str, default: T) -> T {
    std::env::var(name).ok().and_then(|s| s.parse().ok()).unwrap_or(default)
}

/// A checkpoint probe's arguments, `NAME CHECKPOINT_DIR [EPISODES]`: the newest complete
/// checkpoint in the folder (its path, update and env steps printed) and the episode count.
#[allow(dead_code)]
pub fn checkpoint_and_episodes(name: &str, default_episodes: usize) -> (agent::Params, usize) {
    let a: Vec<String> = std::env::args().collect();
    let dir = std::path::Path::new(a.get(1).unwrap_or_else(|| panic!("usage: {name} CHECKPOINT_DIR [EPISODES]")));
    let episodes = a.get(2).and_then(|s| s.parse().ok()).unwrap_or(default_episodes);
    let (newest, p, meta) = agent::checkpoint::load_newest_as_saved(dir).unwrap_or_else(|e| panic!("{e}"));
    println!("{} (update {}, {} env steps)", newest.display(), meta.updates, meta.extra["env_steps"]);
    (p, episodes)
}

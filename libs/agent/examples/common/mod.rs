//! What the examples share: the allocator the nodes use, and their command line: positional
//! arguments, and options written `--name=value` (`--name` alone reads as `--name=1`).

#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

/// The command line's positional arguments, the program's name first. Exits with `usage` when
/// an option is not among `known` or fewer than `needed` positional arguments follow the name.
pub fn args(usage: &str, known: &[&str], needed: usize) -> Vec<String> {
    for a in std::env::args().skip(1).filter(|a| a.starts_with("--")) {
        let name = a[2..].split('=').next().unwrap_or_default();
        if !known.contains(&name) {
            exit(&format!(
                "unknown option --{name} (this example takes {})\nusage: {usage}",
                if known.is_empty() {
                    "none".into()
                } else {
                    known
                        .iter()
                        .map(|k| format!("--{k}"))
                        .collect::<Vec<_>>()
                        .join(", ")
                }
            ));
        }
    }
    let positional: Vec<String> = std::env::args().filter(|a| !a.starts_with("--")).collect();
    if positional.len() <= needed {
        exit(&format!("usage: {usage}"));
    }
    positional
}

/// The option `--name=value` parsed, or `default` when it is absent; exits naming it when its
/// value does not parse.
#[allow(dead_code)]
pub fn opt<T: std::str::FromStr>(name: &str, default: T) -> T {
    match option(name) {
        None => default,
        Some(v) => v
            .parse()
            .unwrap_or_else(|_| exit(&format!("--{name}={v}: not a valid value"))),
    }
}

/// The option `--name=value` as written, if given.
#[allow(dead_code)]
pub fn option(name: &str) -> Option<String> {
    std::env::args().skip(1).find_map(|a| {
        let rest = a.strip_prefix("--")?.strip_prefix(name)?;
        match rest.strip_prefix('=') {
            Some(v) => Some(v.to_string()),
            None if rest.is_empty() => Some("1".to_string()),
            None => None,
        }
    })
}

fn exit(message: &str) -> ! {
    eprintln!("{message}");
    std::process::exit(2)
}

/// A checkpoint probe's arguments, `NAME CHECKPOINT_DIR [EPISODES]`: the newest complete
/// checkpoint in the folder (its path, update and env steps printed) and the episode count.
#[allow(dead_code)]
pub fn checkpoint_and_episodes(a: &[String], default_episodes: usize) -> (agent::Params, usize) {
    let dir = std::path::Path::new(&a[1]);
    let episodes = a
        .get(2)
        .and_then(|s| s.parse().ok())
        .unwrap_or(default_episodes);
    let (newest, p, meta) =
        agent::checkpoint::load_newest_as_saved(dir).unwrap_or_else(|e| panic!("{e}"));
    println!(
        "{} (update {}, {} env steps)",
        newest.display(),
        meta.updates,
        meta.extra["env_steps"]
    );
    (p, episodes)
}

//! The seeds of a fleet's sessions and envs: a run seed, a server index, a reconnection count
//! and an epoch hashed with splitmix64, so nearby inputs share no session or env seed.

/// splitmix64's output function of `z + golden gamma`: a bijection of u64 whose outputs for
/// nearby inputs share no structure.
pub fn splitmix64(z: u64) -> u64 {
    let mut z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// A seed from a sequence of numbers (order matters): each part is mixed into the state with
/// splitmix64, so seeds of (s, ...) and (s + 1, ...) are unrelated.
pub fn hash_seed(parts: &[u64]) -> u64 {
    parts
        .iter()
        .fold(0x6370_3365_725f_7365, |h, &p| splitmix64(h ^ splitmix64(p)))
}

/// The seed of the session a server's `generation`-th (re)connection opens. `epoch` tells runs
/// of one seed apart: a resumed run passes the frame it resumes from, so it draws new episodes.
pub fn session_seed(run_seed: u64, server: u64, generation: u64, epoch: u64) -> u64 {
    hash_seed(&[run_seed, server, generation, epoch])
}

/// The seed of env `env` of a session seeded `session_seed`: env.proto's `env_seed`, which the
/// server derives the same way (proto/testdata/env_seed_vectors.csv). The fleet sends it with
/// the session's first Reset all the same, so every env's stream is the fleet's choice.
pub fn env_seed(session_seed: u64, env: u64) -> u64 {
    hash_seed(&[session_seed, env])
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::HashSet;

    #[test]
    fn seeds_are_the_fixed_values_of_their_formulas() {
        // splitmix64's published first output for state 0, and the derivations' values today:
        // a change of formula changes every run's episodes (and the other languages' copies).
        assert_eq!(splitmix64(0), 0xe220_a839_7b1d_cdaf);
        assert_eq!(splitmix64(1), 0x910a_2dec_8902_5cc1);
        let s = session_seed(1, 0, 0, 0);
        assert_eq!(s, 0x0878_b2b4_5c32_6750);
        assert_eq!(env_seed(s, 0), 0x4c2f_92ff_16d4_863f);
        assert_eq!(env_seed(s, 3), 0x3f3e_dd57_b1c5_8be8);
        assert_eq!(session_seed(7, 2, 5, 25_000), 0x0d58_8e9c_a1ef_6f02);
    }

    #[test]
    fn env_seed_gives_the_protocols_fixed_vectors() {
        // env.proto's env_seed: the vectors the server (Python) and the Node client are tested
        // against too.
        let text = include_str!("../../../proto/testdata/env_seed_vectors.csv");
        let rows: Vec<Vec<u64>> = text
            .lines()
            .filter(|l| !l.is_empty() && !l.starts_with('#') && !l.starts_with("seed,"))
            .map(|l| l.split(',').map(|x| x.parse().expect("a u64")).collect())
            .collect();
        assert!(rows.len() >= 8);
        for r in rows {
            assert_eq!(env_seed(r[0], r[1]), r[2], "env_seed({}, {})", r[0], r[1]);
        }
    }

    #[test]
    fn nearby_run_seeds_share_no_session_or_env_seed() {
        // Consecutive --seed values, 16 servers, 16 reconnections each, 8 envs per session:
        // every session seed and every env seed is distinct (a linear mix such as `seed +
        // server * 10007 + generation * 1000003` fails this for seeds 1 and 2 already).
        let mut sessions = HashSet::new();
        let mut envs = HashSet::new();
        let mut n = 0;
        for run_seed in 0..64u64 {
            for server in 0..16 {
                for generation in 0..16 {
                    let s = session_seed(run_seed, server, generation, 0);
                    assert!(sessions.insert(s), "session seed repeated");
                    for env in 0..8 {
                        envs.insert(env_seed(s, env));
                        n += 1;
                    }
                }
            }
        }
        assert_eq!(envs.len(), n, "an env seed repeated");
        // A resumed run (another epoch) draws seeds the first run never used.
        for run_seed in 0..64u64 {
            for server in 0..16 {
                for generation in 0..16 {
                    let s = session_seed(run_seed, server, generation, 25_000);
                    assert!(
                        !sessions.contains(&s),
                        "a resumed run replays a session seed"
                    );
                }
            }
        }
        // Deterministic: the same inputs give the same seed (reproducible runs).
        assert_eq!(session_seed(1, 2, 3, 4), session_seed(1, 2, 3, 4));
        assert_ne!(session_seed(1, 2, 3, 4), session_seed(1, 3, 2, 4));
    }
}

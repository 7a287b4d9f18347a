//! The setup [`crate::Agent::new`] and [`crate::DrqV2::new`] share: the checks of the config and
//! the action dimension, the seeded weight init under [`crate::init_lock`], the encoder first,
//! then each network in its own store, frozen target copies and the Adams.
use std::sync::MutexGuard;
use tch::{nn, Device};

use crate::adam::Adam;
use crate::config::{Config, Precision};
use crate::encoder::{effective_precision, Encoder};
use crate::{Error, ObsSpec, Result};

/// An agent under construction: torch's generator seeded and held, the encoder built.
pub(crate) struct Setup {
    /// Weight init draws from torch's process-wide generator: held until the agent is built,
    /// so that agents built on several threads still get their seed's weights.
    _init: MutexGuard<'static, ()>,
    device: Device,
    /// The encoder's store and the encoder (None in state mode).
    pub enc_vs: nn::VarStore,
    pub encoder: Option<Encoder>,
    /// The size of the encoder's output (the state's length in state mode).
    pub repr_dim: i64,
}

impl Setup {
    /// Checks `cfg` and `action_dim`, seeds torch's generator with `seed` (holding the init
    /// lock) and builds the encoder for `spec` on `device`, the first network of either agent.
    pub fn new(
        cfg: &Config,
        spec: ObsSpec,
        action_dim: usize,
        device: Device,
        seed: u64,
    ) -> Result<Setup> {
        cfg.validate()?;
        if action_dim == 0 {
            return Err(Error::ObsSpec("action_dim must be > 0".into()));
        }
        let init = crate::init_lock();
        tch::manual_seed(seed as i64);
        let enc_vs = nn::VarStore::new(device);
        let (mut encoder, repr_dim) =
            Encoder::for_spec(&enc_vs.root(), spec, cfg.method.encoder_channels, device)?;
        if let Some(e) = encoder.as_mut() {
            e.bf16 = effective_precision(cfg.method.precision, device) == Precision::Bf16;
        }
        Ok(Setup {
            _init: init,
            device,
            enc_vs,
            encoder,
            repr_dim,
        })
    }

    /// A network `build` initializes in a new store of its own.
    pub fn network<T>(&self, build: impl FnOnce(&nn::Path) -> T) -> (nn::VarStore, T) {
        let vs = nn::VarStore::new(self.device);
        let net = build(&vs.root());
        (vs, net)
    }

    /// The frozen target copy of the network in `online`: `build` makes the same network in a
    /// new store (its init draws from the generator like any other), then `online`'s weights
    /// are copied in.
    pub fn target<T>(
        &self,
        online: &nn::VarStore,
        build: impl FnOnce(&nn::Path) -> T,
    ) -> Result<(nn::VarStore, T)> {
        let (mut vs, net) = self.network(build);
        vs.copy(online)?;
        vs.freeze();
        Ok((vs, net))
    }
}

/// Adam over `vs` with the config's learning rate, betas and epsilon.
pub(crate) fn adam(cfg: &Config, vs: &nn::VarStore) -> Adam {
    Adam::new(
        vs,
        cfg.method.lr,
        cfg.method.adam_beta1,
        cfg.method.adam_beta2,
        cfg.method.adam_eps,
    )
}

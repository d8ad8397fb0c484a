//! The UNet in diffusers' layout loads a `UNet2DConditionModel` that diffusers itself saved
//! (`tests/fixtures/make_diffusers_fixture.py`): every key of the file is used, none of ours is
//! missing, and the forward pass matches diffusers' on the saved inputs.

use candle_core::Device;
use h2r_models::blocks::Bank;
use h2r_models::unet::{Stop, UNet, UNetConfig, UNetInput};
use h2r_nn::{Kernels, VarStore};

/// This package's folder: cargo's `CARGO_MANIFEST_DIR` when it runs the test, else the one the
/// binary was built from (a binary built in another checkout sharing the target folder would
/// otherwise read that checkout's files).
fn manifest_dir() -> std::path::PathBuf {
    std::env::var_os("CARGO_MANIFEST_DIR").map_or_else(|| env!("CARGO_MANIFEST_DIR").into(), std::path::PathBuf::from)
}

fn fixture(name: &str) -> std::path::PathBuf {
    manifest_dir().join("tests/fixtures").join(name)
}

/// The tiny config of the fixture script, in our terms.
fn tiny_sd_config() -> UNetConfig {
    UNetConfig {
        in_channels: 4,
        out_channels: 4,
        block_out_channels: vec![32, 64],
        layers_per_block: 1,
        attention: vec![true, false],
        heads: vec![2, 2],
        cross_attention_dim: 32,
        norm_groups: 8,
        ff_mult: 4,
        temporal: None,
    }
}

#[test]
#[allow(clippy::unwrap_used)]
fn diffusers_unet_loads_by_name_with_every_key_used_and_matches_its_forward() {
    let dev = Device::Cpu;
    let vs = VarStore::new(0, &dev);
    let unet = UNet::new(&tiny_sd_config(), Kernels::Fast, vs.var_builder()).unwrap();
    let file = fixture("tiny_unet/diffusion_pytorch_model.safetensors");
    // `load_matching` fails on any parameter of ours the file lacks, and returns the file's unused keys.
    let unused = vs.load_matching(&file, |_| true).unwrap();
    assert!(unused.is_empty(), "keys of the diffusers file that the network does not use: {unused:?}");
    let n_file = candle_core::safetensors::load(&file, &dev).unwrap().len();
    assert_eq!(vs.named().len(), n_file, "one parameter per key");

    let io = candle_core::safetensors::load(fixture("tiny_unet/io.safetensors"), &dev).unwrap();
    let t: Vec<f32> = io["timestep"].to_vec1().unwrap();
    let inp = UNetInput { timesteps: &t, context: &io["context"], added: None, frames: 1 };
    let out = unet.forward(&io["sample"], &inp, &mut Bank::Off, Stop::Output).unwrap().output.unwrap();
    let want = &io["output"];
    let err = (out - want).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
    let scale = want.abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
    eprintln!("max |ours - diffusers| = {err:.2e} (output scale {scale:.2e})");
    assert!(err < 1e-4 * scale.max(1.0), "forward differs from diffusers' by {err} (scale {scale})");
}

#[test]
#[allow(clippy::unwrap_used)]
fn a_missing_key_is_named() {
    let dev = Device::Cpu;
    let vs = VarStore::new(0, &dev);
    let mut cfg = tiny_sd_config();
    cfg.layers_per_block = 2; // needs resnets.1, which the file does not have
    UNet::new(&cfg, Kernels::Fast, vs.var_builder()).unwrap();
    let e = vs.load_matching(&fixture("tiny_unet/diffusion_pytorch_model.safetensors"), |_| true).unwrap_err();
    assert!(e.to_string().contains("no tensor `down_blocks.0.resnets.1."), "{e}");
}

fn tiny_vae_config() -> h2r_models::vae::VaeConfig {
    h2r_models::vae::VaeConfig {
        in_channels: 3,
        out_channels: 3,
        block_out_channels: vec![16, 32],
        layers_per_block: 1,
        latent_channels: 4,
        norm_num_groups: 8,
        scaling_factor: 0.18215,
    }
}

#[test]
#[allow(clippy::unwrap_used)]
fn diffusers_vae_loads_by_name_with_every_key_used_and_matches_its_encode_and_decode() {
    let dev = Device::Cpu;
    let vs = VarStore::new(0, &dev);
    let vae = h2r_models::vae::AutoencoderKl::new(&tiny_vae_config(), Kernels::Fast, vs.var_builder()).unwrap();
    let file = fixture("tiny_vae/diffusion_pytorch_model.safetensors");
    let unused = vs.load_matching(&file, |_| true).unwrap();
    assert!(unused.is_empty(), "keys of the diffusers VAE file that the network does not use: {unused:?}");
    let io = candle_core::safetensors::load(fixture("tiny_vae/io.safetensors"), &dev).unwrap();
    let close = |a: &candle_core::Tensor, b: &candle_core::Tensor, what: &str| {
        let err = (a - b).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
        let scale = b.abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
        eprintln!("{what}: max |ours - diffusers| = {err:.2e} (scale {scale:.2e})");
        assert!(err < 1e-4 * scale.max(1.0), "{what} differs from diffusers' by {err}");
    };
    let mean = vae.encode_mean(&io["image"]).unwrap();
    close(&mean, &io["latent_mean"], "encode");
    close(&vae.decode(&io["latent_mean"]).unwrap(), &io["decoded"], "decode");
}

#[test]
#[allow(clippy::unwrap_used)]
fn the_vpm_loads_a_diffusers_unet_and_vae_into_its_parts() {
    // The paper topology at the fixture's widths: SD's UNet for both UNets, SD's VAE as the codec.
    use h2r_models::vpm::{Vpm, VpmConfig};
    let dev = Device::Cpu;
    let mut cfg = VpmConfig::paper();
    let mut unet = tiny_sd_config();
    unet.temporal =
        Some(h2r_models::blocks::TemporalConfig { heads: vec![2, 2], attention_blocks: 2, ff_mult: 4, max_frames: 32 });
    cfg.unet = unet;
    cfg.codec = h2r_models::codec::CodecConfig::SdVae(tiny_vae_config());
    cfg.behavior = h2r_models::behavior_extractor::BehaviorExtractorConfig {
        block_out_channels: vec![8, 16],
        conditioning_channels: 32,
    };
    cfg.reference =
        h2r_models::behavior_extractor::ReferenceEncoderConfig { channels: vec![8, 16], embed_dim: 32, clip: None };
    (cfg.width, cfg.height) = (32, 32);
    let vs = VarStore::new(0, &dev);
    let vpm = Vpm::new(&cfg, true, vs.var_builder()).unwrap();
    Vpm::load_sd15(
        &vs,
        &fixture("tiny_unet/diffusion_pytorch_model.safetensors"),
        Some(&fixture("tiny_vae/diffusion_pytorch_model.safetensors")),
    )
    .unwrap();
    // Both UNets now hold the file's conv_in; the motion modules kept their zero proj_out.
    let file = candle_core::safetensors::load(fixture("tiny_unet/diffusion_pytorch_model.safetensors"), &dev).unwrap();
    let named = vs.named();
    let get = |n: &str| named.iter().find(|(k, _)| k == n).unwrap().1.as_tensor().clone();
    for p in ["reference_unet.conv_in.weight", "denoising_unet.conv_in.weight"] {
        let d =
            (get(p) - &file["conv_in.weight"]).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
        assert_eq!(d, 0.0, "{p}");
    }
    assert_eq!(
        get("denoising_unet.mid_block.motion_modules.0.temporal_transformer.proj_out.weight")
            .abs()
            .unwrap()
            .max_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap(),
        0.0
    );
    // A UNet file whose network is another size is refused by name.
    let vs2 = VarStore::new(0, &dev);
    let mut cfg2 = cfg.clone();
    cfg2.unet.block_out_channels = vec![32, 96];
    cfg2.unet.heads = vec![2, 3];
    let _ = Vpm::new(&cfg2, true, vs2.var_builder()).unwrap();
    let e = Vpm::load_sd15(&vs2, &fixture("tiny_unet/diffusion_pytorch_model.safetensors"), None).unwrap_err();
    assert!(e.to_string().contains("shape"), "{e}");
    let b = h2r_models::vpm::zeros_batch(&cfg, 1, 2, &dev).unwrap();
    assert!(vpm.loss(&b, &mut h2r_nn::Rng::new(1)).unwrap().to_scalar::<f32>().unwrap().is_finite());
}

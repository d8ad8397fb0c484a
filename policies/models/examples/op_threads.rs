use candle_core::{Device, Var};
use h2r_nn::{ops, Kernels, Rng, TensorRng};
fn h(v: &candle_core::Tensor) -> u64 {
    let x: Vec<f32> = v.flatten_all().unwrap().to_vec1().unwrap();
    x.iter().fold(0u64, |h, x| h.wrapping_mul(31).wrapping_add(x.to_bits() as u64))
}
fn main() -> candle_core::Result<()> {
    let dev = Device::Cpu;
    let mut rng = Rng::new(1);
    let k = Kernels::Fast;
    for (b, c, o, hh, ww, ks, st, pad) in [(8usize, 48usize, 48usize, 8usize, 14usize, 3usize, 1usize, 1usize), (8, 48, 48, 8, 14, 1, 1, 0), (8, 16, 16, 8, 14, 3, 2, 1), (8, 64, 48, 8, 14, 3, 1, 1)] {
        let x = Var::from_tensor(&rng.randn(&[b, c, hh, ww], &dev)?)?;
        let w = Var::from_tensor(&rng.randn(&[o, c, ks, ks], &dev)?)?;
        let bias = Var::from_tensor(&rng.randn(&[o], &dev)?)?;
        let y = ops::conv2d(x.as_tensor(), w.as_tensor(), bias.as_tensor(), st, pad, k)?;
        let g = y.sqr()?.sum_all()?.backward()?;
        println!("conv {b} {c}->{o} {hh}x{ww} k{ks}: y {:x} dx {:x} dw {:x} db {:x}", h(&y), h(g.get(x.as_tensor()).unwrap()), h(g.get(w.as_tensor()).unwrap()), h(g.get(bias.as_tensor()).unwrap()));
        let gm = Var::from_tensor(&rng.randn(&[c], &dev)?)?;
        let bt = Var::from_tensor(&rng.randn(&[c], &dev)?)?;
        let y = ops::group_norm(x.as_tensor(), gm.as_tensor(), bt.as_tensor(), 8, 1e-5, true, k)?;
        let g = y.sqr()?.sum_all()?.backward()?;
        println!("  gn: y {:x} dx {:x} dg {:x}", h(&y), h(g.get(x.as_tensor()).unwrap()), h(g.get(gm.as_tensor()).unwrap()));
    }
    let x = Var::from_tensor(&rng.randn(&[8, 112, 48], &dev)?)?;
    let y = ops::layer_norm(x.as_tensor(), 1e-5, k)?;
    let g = y.sqr()?.sum_all()?.backward()?;
    println!("ln dx {:x}", h(g.get(x.as_tensor()).unwrap()));
    let y = ops::softmax_last_dim(x.as_tensor(), 0.3, k)?;
    let g = y.sqr()?.sum_all()?.backward()?;
    println!("sm dx {:x}", h(g.get(x.as_tensor()).unwrap()));
    let wl = Var::from_tensor(&rng.randn(&[64, 48], &dev)?)?;
    let bl = Var::from_tensor(&rng.randn(&[64], &dev)?)?;
    let y = ops::linear(x.as_tensor(), wl.as_tensor(), bl.as_tensor(), k)?;
    let g = y.sqr()?.sum_all()?.backward()?;
    println!("lin dx {:x} dw {:x}", h(g.get(x.as_tensor()).unwrap()), h(g.get(wl.as_tensor()).unwrap()));
    let y = ops::gelu(x.as_tensor(), k)?;
    let g = y.sqr()?.sum_all()?.backward()?;
    println!("gelu dx {:x}", h(g.get(x.as_tensor()).unwrap()));
    let x4 = Var::from_tensor(&rng.randn(&[8, 32, 4, 7], &dev)?)?;
    let y = ops::upsample_nearest2x(x4.as_tensor(), k)?;
    let g = y.sqr()?.sum_all()?.backward()?;
    println!("up dx {:x}", h(g.get(x4.as_tensor()).unwrap()));
    Ok(())
}

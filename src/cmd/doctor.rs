//! `afro doctor`.

pub fn run() -> anyhow::Result<()> {
    print!("{}", afro_lowering::doctor::report()?);
    Ok(())
}

"""The Presets tab: load, save, download and upload parameter sets (a part of
:class:`~gaitlab.app.web.app.GaitlabApp`, kept in its own module).

A preset's values are kept as saved (SI units), with one exception: a bundled preset's body
height (0.27 m, the paper's A1 value) becomes the robot's standing height, since the bundled
presets describe a gait, not a robot (:meth:`PresetTab.load_preset`). A user preset or an upload
whose body height the robot cannot stand at is refused with the reason. A rejected upload lists
every problem of the file at once (:mod:`gaitlab.app.web.upload`), and viser's own "File
uploaded successfully" notice is closed beside it.

The tab's form (:class:`PresetForm`: preset list, Load, a name, Save, Download, Upload) is each
browser's own (viser's per-client GUI inside the shared tab): while another browser holds
control, Load and Upload (they change the gait) are disabled; saving or downloading the
parameters in force is for everyone. The message line below it is shared.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

import viser

from gaitlab.app.web import viser_guard
from gaitlab.app.web.callbacks import guarded
from gaitlab.app.web.upload import upload_problems
from gaitlab.core.params import GaitParams
from gaitlab.errors import GaitlabError, PresetError
from gaitlab.robot.presets import (
    Preset,
    PresetExistsError,
    check_preset_name,
    preset_from_json,
    preset_to_json,
)

if TYPE_CHECKING:
    from gaitlab.app.web.app import GaitlabApp

__all__ = ["PresetForm", "PresetTab"]

log = logging.getLogger(__name__)

FormHandler = Callable[[viser.GuiEvent, "PresetForm"], None]


class PresetForm:
    """One browser's preset widgets (build it inside the Presets tab).

    Args:
        gui: the browser's own GUI (``client.gui``).
        names: the presets to choose from; ``selected`` is shown first.
        on_load, on_save, on_download, on_upload: called with the event and this form.
    """

    def __init__(
        self,
        gui: viser.GuiApi,
        names: tuple[str, ...],
        selected: str,
        *,
        on_load: FormHandler,
        on_save: FormHandler,
        on_download: FormHandler,
        on_upload: FormHandler,
    ) -> None:
        self.preset = gui.add_dropdown(
            "Preset", names, initial_value=selected if selected in names else names[0]
        )
        self.load = gui.add_button("Load preset")
        self.name = gui.add_text("Save as", initial_value="my_gait")
        self.save = gui.add_button("Save preset")
        self.download = gui.add_button("Download current as file", icon=viser.Icon.DOWNLOAD)
        self.upload = gui.add_upload_button(
            "Upload preset file", icon=viser.Icon.UPLOAD, mime_type="application/json"
        )
        self.load.on_click(lambda event: on_load(event, self))
        self.save.on_click(lambda event: on_save(event, self))
        self.download.on_click(lambda event: on_download(event, self))
        self.upload.on_upload(lambda event: on_upload(event, self))

    def _controls(self) -> tuple[Any, ...]:
        """The widgets that change the gait (saving and downloading do not)."""
        return (self.preset, self.load, self.upload)

    def set_enabled(self, enabled: bool) -> None:
        """Enable Load and Upload (this browser may drive) or disable them (it watches)."""
        for handle in self._controls():
            if handle.disabled == enabled:
                handle.disabled = not enabled

    def show_names(self, names: tuple[str, ...], selected: str | None = None) -> None:
        """The preset list changed (a save): show it, with ``selected`` chosen if given."""
        self.preset.options = names
        if selected is not None:
            self.preset.value = selected


class PresetTab:
    """The Presets tab's widgets and callbacks; mixed into :class:`GaitlabApp`, whose
    parameters, control lock and error display it uses."""

    def _build_presets_tab(self: GaitlabApp, gui: viser.GuiApi, preset_name: str) -> None:
        """The shared part: the message line (each browser's form goes above it)."""
        self._preset_name = preset_name
        self._preset_md = gui.add_markdown("", order=1e9)  # below every browser's own form

    def _build_preset_form(self: GaitlabApp, gui: viser.GuiApi) -> PresetForm:
        """One browser's form (called inside the Presets tab)."""
        return PresetForm(
            gui,
            tuple(self.presets.names()),
            self._preset_name,
            on_load=self._on_load,
            on_save=self._on_save,
            on_download=self._on_download,
            on_upload=self._on_upload,
        )

    def load_preset(self: GaitlabApp, client_id: int | None, preset: Preset) -> None:
        """Switch to ``preset`` (the gait moves to it smoothly: the oscillators are not reset).

        A preset's values are kept as saved (SI), with one exception: a bundled preset's body
        height (0.27 m, the paper's A1 value) becomes this robot's standing height, since the
        bundled presets describe a gait, not a robot. A user preset whose body height this robot
        cannot stand at is refused with the reason (nothing changes).
        """
        self._require_control(client_id)
        params, note = self._for_this_robot(preset)
        self._set_params(lambda _p: params)
        self._preset_md.content = f"Loaded **{preset.name}**. {preset.description}{note}"

    def _for_this_robot(self: GaitlabApp, preset: Preset) -> tuple[GaitParams, str]:
        """``preset``'s parameters on this robot, and a note on what was adapted."""
        bundled = self.presets.is_bundled(preset.name) and Path(preset.source) == (
            self.presets.path_of(preset.name)
        )
        if not bundled:  # a user preset, an upload (even one named "trot"), a file
            return preset.params, ""
        height = self.ranges.standing_height
        note = (
            f" Body height {height:.3f} m: the {self.model.name}'s standing height (bundled "
            f"presets give the gait; their {preset.params.body_height:.2f} m is the A1's)."
        )
        return preset.params.replace(body_height=height), note

    def _adopt_standing_height(self: GaitlabApp, preset_name: str) -> None:
        """Started on a bundled preset as it is: stand at this robot's height instead of the
        preset's A1 value (see :meth:`load_preset`)."""
        try:
            preset = self.presets.load(preset_name)
        except GaitlabError:
            return
        if self.control.params != preset.params:
            return  # the caller chose other values (--set, a file, code): keep them
        params, note = self._for_this_robot(preset)
        if params != self._params:
            self.control.set_params(params)
            # Stand up to the new height from the start (the runner's first pose was for the
            # old one; switching heights as the gait starts would kick the robot).
            self.control.reset()
            self._params = params
            log.info("preset %s:%s", preset.name, note)

    @guarded
    def _on_load(self: GaitlabApp, event: viser.GuiEvent, form: PresetForm) -> None:
        try:
            self.load_preset(event.client.client_id, self.presets.load(form.preset.value))
        except GaitlabError as exc:
            self._show_error(str(exc), event.client.client_id, where=self._preset_md)

    @guarded
    def _on_save(self: GaitlabApp, event: viser.GuiEvent, form: PresetForm) -> None:
        client = event.client
        name = str(form.name.value).strip()
        try:
            check_preset_name(name)
            preset = Preset(
                name, self._params, f"saved from the gaitlab web app ({self.model.name})"
            )
            try:
                self.presets.save(preset)
            except PresetExistsError:
                self._confirm_overwrite(client, preset, form)
                return
            self._preset_saved(name, form)
        except GaitlabError as exc:
            self._show_error(str(exc), client.client_id, where=self._preset_md)

    def _confirm_overwrite(
        self: GaitlabApp, client: viser.ClientHandle, preset: Preset, form: PresetForm
    ) -> None:
        with client.gui.add_modal(f"Overwrite preset '{preset.name}'?") as modal:
            client.gui.add_markdown(f"A preset named **{preset.name}** exists. Replace it?")
            yes = client.gui.add_button("Overwrite", color="red")
            no = client.gui.add_button("Cancel")

            @yes.on_click
            def _(_e: viser.GuiEvent) -> None:
                modal.close()
                try:
                    self.presets.save(preset, overwrite=True)
                    self._preset_saved(preset.name, form)
                except GaitlabError as exc:
                    self._show_error(str(exc), client.client_id, where=self._preset_md)

            no.on_click(lambda _e: modal.close())

    def _preset_saved(self: GaitlabApp, name: str, form: PresetForm) -> None:
        """Every browser's list shows the new preset; the saver's has it selected."""
        names = tuple(self.presets.names())
        self._for_each_browser(
            lambda _client_id, w: w.presets.show_names(names, name if w.presets is form else None)
        )
        self._preset_md.content = f"Saved **{name}** to `{self.presets.user_dir}`."

    @guarded
    def _on_download(self: GaitlabApp, event: viser.GuiEvent, form: PresetForm) -> None:
        name = str(form.name.value).strip() or "gaitlab_preset"
        try:
            check_preset_name(name)
        except PresetError:
            name = "gaitlab_preset"
        text = preset_to_json(
            Preset(name, self._params, f"downloaded from gaitlab ({self.model.name})")
        )
        event.client.send_file_download(f"{name}.json", text.encode(), save_immediately=True)

    @guarded
    def _on_upload(self: GaitlabApp, event: viser.GuiEvent, form: PresetForm) -> None:
        upload = event.target.value
        client_id = event.client.client_id if event.client else None
        stem = upload.name.rsplit(".", 1)[0]
        try:
            preset = preset_from_json(
                upload.content, source=upload.name, name=stem if stem else None
            )
        except GaitlabError as exc:
            problems = upload_problems(upload.content, upload.name, exc)
            listed = (
                problems[0]
                if len(problems) == 1
                else "; ".join(f"({k}) {p}" for k, p in enumerate(problems, 1))
            )
            count = "1 problem" if len(problems) == 1 else f"{len(problems)} problems"
            if event.client is not None:
                viser_guard.hide_upload_notice(self.server, event.client, form.upload)
            self._show_error(
                f"Upload rejected, nothing changed ({count}): {listed}",
                client_id,
                where=self._preset_md,
            )
            return
        try:
            self.load_preset(client_id, preset)
        except GaitlabError as exc:
            if event.client is not None:
                viser_guard.hide_upload_notice(self.server, event.client, form.upload)
            self._show_error(
                f"Upload rejected, nothing changed: {exc}", client_id, where=self._preset_md
            )

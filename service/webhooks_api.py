"""``/v1/webhook-secret``: the calling key's webhook signing secret, and its rotation."""

from __future__ import annotations

from fastapi import APIRouter

from api_schema.jobs import WebhookSecret
from service.auth import Owner
from service.jobs_api import State, error_responses
from service.webhooks import owner_secret

router = APIRouter(prefix="/v1/webhook-secret", tags=["webhooks"])


@router.get(
    "",
    response_model=WebhookSecret,
    summary="The secret webhooks of your jobs are signed with",
    responses=error_responses(),
)
async def get_secret(owner: Owner, st: State) -> WebhookSecret:
    return WebhookSecret(secret=await owner_secret(st, owner))


@router.post(
    "/rotate",
    response_model=WebhookSecret,
    summary="Replace the secret (messages from now on are signed with the new one)",
    responses=error_responses(),
)
async def rotate_secret(owner: Owner, st: State) -> WebhookSecret:
    return WebhookSecret(secret=await owner_secret(st, owner, rotate=True))
